"""Glue between encoders, decoders and servo policies (`diffhead.adapters`).

* `DiffusionDecoder`, `RegressionDecoder`: feature (B, F) -> twist chunk (B, H, 6).
* `ServoPolicy`: encoder + decoder + receding-horizon action queue, save / load.
* `retrofit`: one call that swaps a network's regression decoder for a diffusion decoder.
* `OnnxPolicy`: a policy written by `ServoPolicy.export_onnx`, run by onnxruntime (extra `deploy`).
* `graphdiffvs`, `graphvs_policy`: the GraphVS backbone with a diffusion decoder / as a policy.
* `ENCODERS`, `DECODERS`: `diffhead.registry`'s registries. Importing this package imports
  `diffhead.backbones` and the decoders, so they hold every built-in part; read them here.
"""

from diffhead import backbones  # noqa: F401  (registers the encoders)
from diffhead.registry import DECODERS, ENCODERS

from .decoders import DiffusionDecoder, HeadDecoder, RegressionDecoder
from .deploy import OnnxPolicy
from .graph import graphdiffvs, graphvs_policy
from .policy import ServoPolicy, obs_to_tensors, shipped_checkpoints
from .retrofit import retrofit

__all__ = [
    "DECODERS",
    "DiffusionDecoder",
    "ENCODERS",
    "HeadDecoder",
    "OnnxPolicy",
    "RegressionDecoder",
    "ServoPolicy",
    "graphdiffvs",
    "graphvs_policy",
    "obs_to_tensors",
    "retrofit",
    "shipped_checkpoints",
]
