"""Glue between encoders, decoders and servo policies (diffhead.adapters)."""
