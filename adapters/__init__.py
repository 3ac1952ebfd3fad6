"""Glue between encoders, decoders and servo policies (`diffhead.adapters`).

* `DiffusionDecoder`, `RegressionDecoder`: feature (B, F) -> twist chunk (B, H, 6).
* `ServoPolicy`: encoder + decoder + receding-horizon action queue, save / load.
* `retrofit`: one call that swaps a network's regression decoder for a diffusion decoder.
"""

from .decoders import DiffusionDecoder, HeadDecoder, RegressionDecoder
from .policy import ServoPolicy, obs_to_tensors, shipped_checkpoints
from .retrofit import retrofit

__all__ = [
    "DiffusionDecoder",
    "HeadDecoder",
    "RegressionDecoder",
    "ServoPolicy",
    "obs_to_tensors",
    "retrofit",
    "shipped_checkpoints",
]
