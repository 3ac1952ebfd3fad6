"""`VisibilityFilter`: a safety filter between any servo policy and the robot.

A learned policy imitates its expert closely where the expert's states are common and less so
where they are rare; goals turned by nearly 180 deg are the rare case, and there a student can
swing a corner out of the image or fly the camera through the board plane (the tag then shows
its back), where the expert, which has an image-keeping term and a plane barrier, never does.
The filter gives any policy those two guarantees from what the camera sees, with the smallest
change to its twist:

    xi = argmin ||xi - xi_policy||^2  s.t.  every corner stays `margin_px` inside the image,
                                           the camera stays `clearance` m above the board,

both as control barriers that let a gap shrink by at most the factor (1 - rate dt) per step
(`laws.image_border_barrier`, `laws.plane_barrier`), solved by `laws.project_twist`. The
depths and the board's plane come from PnP on the observed corners and the known board
(`control.pnp.board_points`), so it reads no privileged field and runs on a real camera
behind a torch, ONNX or classical policy alike. A constraint binds only where a corner heads
for the border faster than `rate` times its gap to the band (or the camera for the board
plane), so a fast twist far from the goal may be slowed, and a small one passes unchanged
(bit for bit). A goal lies outside the band and the plane's clearance (goals are sampled 20 px
inside the image, at least 0.4 m above the board), where a converging policy's twist goes to
zero: the filter does not move the policy's fixed point.
"""

from __future__ import annotations

import numpy as np

from diffhead.control.defaults import BOARD_CLEARANCE, GAIN, VISIBILITY_MARGIN_PX
from diffhead.control.laws import image_border_barrier, plane_barrier, project_twist
from diffhead.control.pnp import board_points
from diffhead.obs import ServoObs

__all__ = [
    "VisibilityFilter",
]


def _check_number(name: str, value: object, what: str, positive: bool) -> None:
    """ValueError naming `name` unless value is a finite int or float, >= 0 (> 0 if positive)."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (number and np.isfinite(value) and (value > 0 if positive else value >= 0)):
        raise ValueError(f"{name} must be {what}, got {value!r}")


class VisibilityFilter:
    """Wrap `policy` (anything with `reset(mask=None)` and `act(obs) -> (B, 6)`) so that its
    twists keep the tag in view and the camera on the board's printed side.

    Args:
        policy: the servo policy whose twists are filtered (`ServoPolicy`, `OnnxPolicy`, a
            classical controller, ...), or None for a filter used by `filter(twist, obs)`
            alone (a policy's own safety filter, `ServoPolicy.safety`).
        board: the TagBoard (object, config dict or preset name) the corners belong to;
            default the policy's `board` (an `OnnxPolicy` has its exported policy's), else
            one 0.2 m tag. The depths come from its size: a wrong tag size misjudges them.
        camera: the `sim.Camera` whose image the corners are kept in (its size and
            intrinsics; the corners of a `ServoObs` are normalized by it). Default `Camera()`.
        margin_px: the border band (px) no corner may enter (`VISIBILITY_MARGIN_PX`).
        clearance: the camera's least height above the board's printed face (m); None
            keeps only the image constraints.
        rate: the barriers' rate (1/s); rate * dt < 1 for the guarantee (dt the control
            period). Default the servo gain, as the expert's plane barrier.

    An env whose current view PnP cannot solve (a corner not detected) gets the policy's
    twist unchanged: a corner policy gives such an env a zero twist anyway.
    """

    def __init__(
        self,
        policy,
        *,
        board=None,
        camera=None,
        margin_px: float = VISIBILITY_MARGIN_PX,
        clearance: float | None = BOARD_CLEARANCE,
        rate: float = GAIN,
    ) -> None:
        from diffhead.sim.board import as_board  # the world's board and camera; sim imports control
        from diffhead.sim.camera import Camera

        if policy is not None and (
            not callable(getattr(policy, "act", None))
            or not callable(getattr(policy, "reset", None))
        ):
            raise TypeError(
                f"policy must have reset(mask=None) and act(obs), got {type(policy).__name__}"
            )
        _check_number("margin_px", margin_px, "pixels >= 0", positive=False)
        _check_number("rate", rate, "a number > 0 (1/s)", positive=True)
        if clearance is not None:
            _check_number("clearance", clearance, "None or metres >= 0", positive=False)
        self.policy = policy
        self._board = as_board(board if board is not None else getattr(policy, "board", None))
        self._corners = self._board.corners  # (N, 3) board frame, computed once
        self.camera = camera if camera is not None else Camera()
        if 2 * margin_px >= min(self.camera.width, self.camera.height):
            raise ValueError(
                f"margin_px={margin_px} leaves no image inside a "
                f"{self.camera.width}x{self.camera.height} camera"
            )
        self.margin_px, self.rate = float(margin_px), float(rate)
        self.clearance = None if clearance is None else float(clearance)
        c, m = self.camera, self.margin_px
        # the box of allowed normalized coordinates: pixel centres m px inside the border
        self._lo = c.normalize(np.array([m - 0.5, m - 0.5]))
        self._hi = c.normalize(np.array([c.width - 0.5 - m, c.height - 0.5 - m]))

    @property
    def board(self) -> dict:
        """The board's config (read by `evaluate`)."""
        return self._board.to_dict()

    @property
    def n_obs(self) -> int:
        """The wrapped policy's frames per observation (read by `evaluate`)."""
        return int(getattr(self.policy, "n_obs", 1))

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.policy.reset(mask)

    def act(self, obs: ServoObs) -> np.ndarray:
        """The policy's twists (B, 6), each moved to the nearest one that keeps its env's
        corners `margin_px` inside the image and the camera `clearance` above the board.
        A policy that predicts from the twists it commands (`executed`: a corner filter, the
        filtered anchor) is told the filtered twist."""
        twist = self.filter(self.policy.act(obs), obs)
        self.executed(twist)
        return twist

    def executed(self, twist: np.ndarray) -> None:
        """Pass the twists (B, 6) the robot ran to the wrapped policy, if it uses them."""
        executed = getattr(self.policy, "executed", None)
        if executed is not None:
            executed(twist)

    def filter(self, twist: np.ndarray, obs: ServoObs) -> np.ndarray:
        """`twist` (B, 6) (m/s, rad/s, camera frame) filtered for the current view of `obs`
        (its last frame of corners, normalized by `camera`). Returns float64 (B, 6)."""
        twist = np.asarray(twist, dtype=np.float64)
        if twist.shape != (obs.batch_size, 6):
            raise ValueError(f"twist must be ({obs.batch_size}, 6), got {twist.shape}")
        corners = self._corners
        if obs.n_points != len(corners):
            raise ValueError(f"observations hold {obs.n_points} corners, the board {len(corners)}")
        x, valid = obs.current[:, -1], np.asarray(obs.valid, dtype=bool)
        rows = np.flatnonzero(valid.all(axis=-1))
        if rows.size == 0:
            return twist
        P, solved = board_points(x[rows], valid[rows], corners)
        rows, P = rows[solved], P[solved]
        if rows.size == 0:
            return twist
        a, b = image_border_barrier(x[rows], P[..., 2], self._lo, self._hi, self.rate)
        if self.clearance is not None:
            a_p, b_p = plane_barrier(P, self.clearance, self.rate)
            a = np.concatenate([a, a_p[:, None]], axis=1)
            b = np.concatenate([b, b_p[:, None]], axis=1)
        out = twist.copy()
        out[rows] = project_twist(twist[rows], a, b)
        return out

    def __repr__(self) -> str:
        return (
            f"VisibilityFilter({self.policy!r}, margin_px={self.margin_px}, "
            f"clearance={self.clearance}, rate={self.rate})"
        )
