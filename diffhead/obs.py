"""The one observation type that flows from a servo world to a policy.

Defined in the core so that encoders and adapters never import the world (`diffhead.sim`
re-exports it). All arrays are numpy, float64 unless noted; B is the batch (number of envs),
N the number of target points, T = n_obs the observation history (oldest first, the last
frame is the current one).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class ServoObs:
    """A batch of servo observations.

    Attributes:
        current: (B, T, N, 2) normalized image coordinates x = K^-1 [u, v, 1] of the target
            points in the last T frames (oldest first). Entries of undetected points are 0.
        desired: (B, N, 2) normalized coordinates of the same points in the goal image.
        valid: (B, N) bool, True where the point is detected in the current frame.
        points: (B, N, 3) privileged: true 3D points in the current camera frame (metres).
        points_star: (B, N, 3) privileged: true 3D points in the desired camera frame (metres).
        pose: (B, 4, 4) privileged: current camera pose in the desired camera frame, T_dc.

    Only experts, classical baselines and the "w/ Pose" variant may read the privileged fields;
    they are None for observations that come from real images.
    """

    current: np.ndarray
    desired: np.ndarray
    valid: np.ndarray
    points: np.ndarray | None = None
    points_star: np.ndarray | None = None
    pose: np.ndarray | None = None

    @property
    def batch_size(self) -> int:
        return int(self.current.shape[0])

    @property
    def n_obs(self) -> int:
        return int(self.current.shape[1])

    @property
    def n_points(self) -> int:
        return int(self.current.shape[2])

    def validate(self) -> ServoObs:
        """Check shapes and finiteness; raise ValueError saying what was expected. Returns self."""
        cur = np.asarray(self.current)
        if cur.ndim != 4 or cur.shape[-1] != 2:
            raise ValueError(f"ServoObs.current must be (B, n_obs, N, 2), got {cur.shape}")
        b, _, n, _ = cur.shape
        expected = {
            "desired": (b, n, 2),
            "valid": (b, n),
            "points": (b, n, 3),
            "points_star": (b, n, 3),
            "pose": (b, 4, 4),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is None:
                continue
            if tuple(np.shape(value)) != shape:
                raise ValueError(f"ServoObs.{name} must be {shape}, got {tuple(np.shape(value))}")
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None and f.name != "valid" and not np.all(np.isfinite(value)):
                raise ValueError(f"ServoObs.{f.name} contains NaN or inf")
        return self

    def select(self, index) -> ServoObs:
        """The observations of a subset of the batch (`index` as for numpy, on axis 0)."""
        kwargs = {}
        for f in fields(self):
            value = getattr(self, f.name)
            kwargs[f.name] = None if value is None else value[index]
        return ServoObs(**kwargs)
