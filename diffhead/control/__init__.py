"""Servo laws, the expert and classical baselines (the world side: knows nothing of learners).

Every controller is a policy: `reset(mask=None)`, `act(obs: ServoObs) -> twist (B, 6)`.
"""

from diffhead.control.defaults import DT, GAIN, HYBRID_IMAGE_WEIGHT, MAX_LOST_FRAMES, MAX_STEPS
from diffhead.control.laws import (
    hybrid_points,
    ibvs_points,
    image_point_interaction,
    least_squares_twist,
    pbvs_points,
    pbvs_pose,
    point3d_interaction,
)
from diffhead.control.policies import (
    CONTROLLERS,
    IBVS,
    IMAGE_ONLY,
    PBVS,
    Expert,
    PnPPBVS,
    make_controller,
)

__all__ = [
    "CONTROLLERS",
    "DT",
    "GAIN",
    "HYBRID_IMAGE_WEIGHT",
    "IBVS",
    "IMAGE_ONLY",
    "MAX_LOST_FRAMES",
    "MAX_STEPS",
    "PBVS",
    "PnPPBVS",
    "Expert",
    "hybrid_points",
    "ibvs_points",
    "image_point_interaction",
    "least_squares_twist",
    "make_controller",
    "pbvs_points",
    "pbvs_pose",
    "point3d_interaction",
]
