"""Encoders that turn servo observations into a condition vector (diffhead.backbones)."""
