"""diffhead: diffusion-policy heads for visual-servoing networks (DiffusionVS).

The core imports only torch and numpy; the servo world (`diffhead.sim`), controllers,
training, benchmarks, backbones and adapters are subpackages.
"""

from diffhead.codec import VelocityCodec, softplus_inv
from diffhead.heads import ActionHead, DiffusionHead, HeadConfig, RegressionHead, build_head
from diffhead.obs import ServoObs
from diffhead.schedules import CosineSchedule
from diffhead.serialization import load_checkpoint, load_state_dict_strict, save_checkpoint

__version__ = "0.2.0.dev0"

__all__ = [
    "ActionHead",
    "CosineSchedule",
    "DiffusionHead",
    "HeadConfig",
    "RegressionHead",
    "ServoObs",
    "VelocityCodec",
    "__version__",
    "build_head",
    "load_checkpoint",
    "load_state_dict_strict",
    "save_checkpoint",
    "softplus_inv",
]
