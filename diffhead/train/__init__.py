"""diffhead.train (being built)."""
