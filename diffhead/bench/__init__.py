"""diffhead.bench (being built)."""
