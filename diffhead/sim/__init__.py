"""The servo world: a batched camera over an AprilTag board (analytic projection, PyBullet
rendering and OpenCV detection). Needs the `sim` extra only where it renders or detects."""

from diffhead.obs import ServoObs
from diffhead.sim.board import TagBoard
from diffhead.sim.camera import Camera

__all__ = ["Camera", "ServoObs", "TagBoard"]
