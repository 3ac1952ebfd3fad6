"""diffhead.control (being built)."""
