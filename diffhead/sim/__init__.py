"""diffhead.sim (being built)."""
