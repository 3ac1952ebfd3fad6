"""diffhead: diffusion-policy heads for visual-servoing networks (DiffusionVS).

The core imports only torch and numpy; the servo world (`diffhead.sim`), controllers,
training, benchmarks, backbones and adapters are subpackages.
"""

from diffhead.obs import ServoObs

__version__ = "0.1.0"

__all__ = ["ServoObs", "__version__"]
