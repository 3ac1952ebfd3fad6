"""The filtered classical anchor: PnP pose estimates through a Kalman filter whose prediction
is the twist just commanded, then a 3D-point law with ViSP's adaptive gain.

Why: with per-frame corner noise a PnP controller acts on each frame's noisy solve, so its
twist jitters and it stops a few millimetres off (docs/camera.md, "Results"). The board is
still and the camera moves by the twist the controller commanded, so the pose of the board in
the camera is predicted exactly by that twist and each new solve only needs to correct the
prediction: an average over many frames, weighted by what each solve can resolve.

`PoseKalman` is that filter, batched over envs, without a Python loop over envs (but for
its PnP starts): the state is the board's pose in the camera,
T_cb (4x4), with a covariance Sigma (6x6) on its left perturbation T = exp(eps) T_hat, eps =
(v, w) in the camera frame.

* Predict (the camera moved by M = exp(xi dt) with the commanded twist xi): T_hat <- M^-1
  T_hat, Sigma <- Ad(M^-1) Sigma Ad(M^-1)^T + Q, Q = diag(q_t^2 I, q_r^2 I) + (q_motion |xi dt|)^2
  (a random walk per frame, plus an execution error proportional to the motion). This is the
  constant-velocity model with the velocity known: it is the commanded twist (exact in this
  world; a real robot's tracking error is what q_motion covers).
* Update (an iterated extended Kalman filter on the corners themselves): the frame's
  normalized corners x against their projections h(T) at the predicted pose, noise std
  `corner_std` per coordinate; three Gauss-Newton steps on ||eps||^2_Sigma^-1 +
  ||x - h(exp(eps) T_hat)||^2 / corner_std^2, then T_hat <- exp(eps) T_hat, Sigma <- (Sigma^-1
  + J^T J / corner_std^2)^-1. Linearized at the prediction, a frame cannot flip the pose to
  planar PnP's mirror solution, which a far, nearly frontal tag otherwise does now and then.
  A frame whose innovation is improbable (its normalized square above its degrees of freedom
  m by more than `gate` std, m + gate sqrt(2 m)) is rejected, unless `max_rejects` frames in a
  row were: then, as on an episode's first frame, the filter starts from the frame's PnP
  solve (`pnp.board_poses`) with that solve's information as its covariance.

Latency: with corners `latency` frames old, the filter runs at the frames' time and the law
reads its estimate moved on by the `latency` twists commanded since (a Smith predictor).

`BoardTracker` runs the filter on a stream of observations with that latency; `CornerFilter`
gives any policy that reads corners the same estimate (`ServoPolicy.corner_filter`): the
board's corners projected at it replace the frame's.

`FilteredPnPPBVS` (registered as "pnp-pbvs-kf" and "pnp-hybrid-kf") applies the paper's law (or
the hybrid law) to the filtered board corners and the goal view's PnP corners, with ViSP's
adaptive gain (vpAdaptiveGain): lambda(x) = (l0 - l_inf) exp(-l0' x / (l0 - l_inf)) + l_inf,
x = the error's infinity norm max |P - P*| (m). The laws are linear in their gain (their
barrier included), so the twist is lambda(x) times the law at gain 1. The defaults were tuned
on validation episodes (seed 1, never the tables' seed 0) under per-frame corner noise:
see `FILTER_DEFAULTS` and docs/camera.md.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from diffhead.control.defaults import BOARD_CLEARANCE, DT, HYBRID_IMAGE_WEIGHT
from diffhead.control.laws import hybrid_points, pbvs_points
from diffhead.control.pnp import GoalPoses, board_poses, camera_points
from diffhead.geometry import se3_adjoint, se3_exp, se3_inv, skew
from diffhead.obs import ServoObs

__all__ = [
    "FILTER_DEFAULTS",
    "KALMAN_PARAMS",
    "BoardTracker",
    "CornerFilter",
    "FilteredPnPPBVS",
    "PoseKalman",
    "adaptive_gain",
    "se3_adjoint",
]

LAWS = ("hybrid", "paper")
"""The laws it applies (`policies.EXPERT_LAWS`: this module does not import the policies)."""

FILTER_DEFAULTS = {
    "corner_std": 3e-3,
    "q_t": 5e-5,
    "q_r": 2.5e-4,
    "q_motion": 0.2,
    "gate": 6.0,
    "max_rejects": 5,
    "gain_zero": 4.0,
    "gain_inf": 1.5,
    "gain_slope": 30.0,
}
"""The filtered anchor's parameters (see the module doc and `FilteredPnPPBVS`)."""


def adaptive_gain(x: np.ndarray, gain_zero: float, gain_inf: float, slope: float) -> np.ndarray:
    """ViSP's vpAdaptiveGain: (l0 - l_inf) exp(-l0' x / (l0 - l_inf)) + l_inf, x >= 0; the
    constant l_inf where l0 = l_inf."""
    x = np.asarray(x, dtype=np.float64)
    a = gain_zero - gain_inf
    if abs(a) <= 1e-12:
        return np.full(x.shape, float(gain_inf))
    return a * np.exp(-slope / a * x) + gain_inf


def projection_jacobian(T_cb: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The normalized projections h (B, N, 2) of `corners` (N, 3) seen at T_cb (B, 4, 4) and
    their Jacobian J (B, N, 2, 6) with respect to the left perturbation eps = (v, w) of T_cb
    (P = exp(eps) T_cb p: dP/deps = [I, -[P]x])."""
    P = camera_points(T_cb, corners)  # (B, N, 3)
    X, Y, Z = P[..., 0], P[..., 1], np.maximum(P[..., 2], 1e-6)
    d_proj = np.zeros(P.shape[:-1] + (2, 3))
    d_proj[..., 0, 0] = d_proj[..., 1, 1] = 1.0 / Z
    d_proj[..., 0, 2], d_proj[..., 1, 2] = -X / Z**2, -Y / Z**2
    d_point = np.concatenate([np.broadcast_to(np.eye(3), P.shape + (3,)), -skew(P)], axis=-1)
    return np.stack([X / Z, Y / Z], axis=-1), d_proj @ d_point


class PoseKalman:
    """The board's pose in each env's camera, filtered (see the module doc).

    corners: (N, 3) the board's corners (board frame, m); corner_std: the corners' noise std
    (normalized units); q_t (m), q_r (rad): per-frame random walk; q_motion: execution error as
    a fraction of each frame's commanded motion; gate: a frame is rejected when its innovation's
    normalized square exceeds its degrees of freedom m by more than `gate` standard deviations
    (m + gate sqrt(2 m)); max_rejects: consecutive rejections before a restart from PnP.
    """

    ITERATIONS = 3
    """Gauss-Newton iterations of the update (an iterated EKF: the projection is nonlinear)."""

    def __init__(
        self,
        corners: np.ndarray,
        corner_std: float,
        q_t: float,
        q_r: float,
        q_motion: float,
        gate: float,
        max_rejects: int,
    ) -> None:
        self.corners = np.asarray(corners, dtype=np.float64)
        self.corner_std, self.q_t, self.q_r = float(corner_std), float(q_t), float(q_r)
        self.q_motion, self.gate, self.max_rejects = float(q_motion), float(gate), int(max_rejects)
        self.T = self.Sigma = self.started = self.rejects = None

    def ensure(self, B: int) -> None:
        if self.T is None or len(self.T) != B:
            self.T = np.tile(np.eye(4), (B, 1, 1))
            self.Sigma = np.tile(np.eye(6), (B, 1, 1))
            self.started = np.zeros(B, dtype=bool)
            self.rejects = np.zeros(B, dtype=np.int64)

    def reset(self, mask: np.ndarray | None = None) -> None:
        if self.started is not None:
            self.started[slice(None) if mask is None else mask] = False

    def predict(self, twist: np.ndarray, dt: float) -> None:
        """The camera moved by exp(twist dt) (twist (B, 6)) since the last frame."""
        M_inv = se3_inv(se3_exp(twist * dt))
        Ad = se3_adjoint(M_inv)
        motion = np.linalg.norm(twist * dt, axis=-1)
        q = np.concatenate([np.full(3, self.q_t**2), np.full(3, self.q_r**2)])
        Q = np.eye(6) * q + np.eye(6) * ((self.q_motion * motion) ** 2)[:, None, None]
        self.T = M_inv @ self.T
        self.Sigma = Ad @ self.Sigma @ np.swapaxes(Ad, 1, 2) + Q

    def update(self, x: np.ndarray, valid: np.ndarray) -> None:
        """Fuse a frame's normalized corners x (B, N, 2) where `valid` (B, N); envs not started
        (or restarting) start from the frame's PnP solve where it has one."""
        B, N = valid.shape
        w = valid.astype(np.float64)[..., None].repeat(2, axis=-1).reshape(B, 2 * N)  # (B, 2N)
        dof = w.sum(-1)
        live = self.started & (dof >= 8)
        info0 = np.linalg.inv(self.Sigma)
        eps = np.zeros((B, 6))
        T = self.T
        for i in range(self.ITERATIONS):
            h, J = projection_jacobian(T, self.corners)
            J = J.reshape(B, 2 * N, 6) * w[..., None]
            r = (x - h).reshape(B, 2 * N) * w
            if i == 0:  # the innovation's test, at the prediction
                S = J @ self.Sigma @ np.swapaxes(J, 1, 2) + self.corner_std**2 * np.eye(J.shape[1])
                d2 = np.einsum("bi,bij,bj->b", r, np.linalg.inv(S), r)  # unseen rows add 0
                accept = live & (d2 <= dof + self.gate * np.sqrt(2 * np.maximum(dof, 1)))
            JtJ = np.swapaxes(J, 1, 2) @ J / self.corner_std**2
            A = info0 + JtJ
            g = np.einsum("bki,bk->bi", J, r) / self.corner_std**2 - np.einsum(
                "bij,bj->bi", info0, eps
            )
            eps = eps + np.linalg.solve(A, g[..., None])[..., 0]
            T = se3_exp(eps) @ self.T
        reject = live & ~accept
        self.rejects = np.where(reject, self.rejects + 1, np.where(accept, 0, self.rejects))
        self.T = np.where(accept[:, None, None], T, self.T)
        self.Sigma = np.where(accept[:, None, None], np.linalg.inv(A), self.Sigma)
        restart = (~self.started | (reject & (self.rejects >= self.max_rejects))) & (dof >= 8)
        rows = np.flatnonzero(restart)
        if len(rows):
            T_m, solved = board_poses(x[rows], valid[rows], self.corners)
            rows, T_m = rows[solved], T_m[solved]
        if len(rows):
            _, J = projection_jacobian(T_m, self.corners)
            J = J.reshape(len(rows), 2 * N, 6) * w[rows][..., None]
            info = np.swapaxes(J, 1, 2) @ J / self.corner_std**2
            self.T[rows] = T_m
            self.Sigma[rows] = np.linalg.inv(info + 1e-9 * np.eye(6))
            self.rejects[rows] = 0
            self.started[rows] = True


KALMAN_PARAMS = ("corner_std", "q_t", "q_r", "q_motion", "gate", "max_rejects")
"""The `FILTER_DEFAULTS` of the filter itself (the rest are the anchor's gain)."""


def _filter_params(params: dict, allowed: tuple[str, ...]) -> dict:
    """`FILTER_DEFAULTS` restricted to `allowed`, overridden by `params`, each checked."""
    unknown = set(params) - set(allowed)
    if unknown:
        raise ValueError(
            f"unknown filter parameters {sorted(unknown)}; valid: {', '.join(allowed)}"
        )
    p = {k: FILTER_DEFAULTS[k] for k in allowed} | dict(params)
    for name in allowed:
        value = p[name]
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"filter parameter {name} must be a number, got {value!r}")
        if not np.isfinite(value) or (name != "gain_slope" and value < 0):
            raise ValueError(f"filter parameter {name} must be a number >= 0, got {value}")
    return p


def _check_timing(latency: object, dt: float) -> None:
    if isinstance(latency, bool) or not isinstance(latency, (int, np.integer)) or latency < 0:
        raise ValueError(f"latency must be an int of frames >= 0, got {latency!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive time in seconds, got {dt}")


class BoardTracker:
    """`PoseKalman` run frame by frame on a stream of observations, with the twists commanded
    since each frame: the board's pose in each env's camera now (see the module doc).

    corners: (N, 3) the board's corners (board frame, m); latency: frames between an
    exposure and the step reading it; dt: the control period (s); params: `KALMAN_PARAMS`.

    Per step: `track(obs)` predicts with the twist commanded `latency` + 1 steps ago, fuses
    the frame and returns the estimate moved on by the `latency` twists commanded since;
    `commanded(twist)` then records this step's twist (called again, it replaces it: the
    twist a robot executed, when it differs from the one a policy returned).
    """

    def __init__(self, corners: np.ndarray, latency: int, dt: float, params: dict) -> None:
        _check_timing(latency, dt)
        self.filter = PoseKalman(corners, **{k: params[k] for k in KALMAN_PARAMS})
        self.latency, self.dt = int(latency), float(dt)
        self._twists: np.ndarray | None = None  # (B, latency + 1, 6), oldest first

    @property
    def started(self) -> np.ndarray:
        """(B,) bool: envs the filter has an estimate for."""
        return self.filter.started

    def reset(self, mask: np.ndarray | None = None) -> None:
        if mask is not None and np.asarray(mask).dtype != bool:
            raise ValueError(f"reset mask must be a bool array, got dtype {np.asarray(mask).dtype}")
        self.filter.reset(mask)
        if self._twists is not None:
            self._twists[slice(None) if mask is None else mask] = 0.0

    def track(self, obs: ServoObs) -> np.ndarray:
        """T_cb (B, 4, 4): the board in each camera now (meaningful where `started`)."""
        n = len(self.filter.corners)
        if obs.n_points != n:
            raise ValueError(f"observations hold {obs.n_points} corners, the board {n}")
        B = obs.batch_size
        if self._twists is None or len(self._twists) != B:
            self._twists = np.zeros((B, self.latency + 1, 6))
        f = self.filter
        f.ensure(B)
        # the frame's time is `latency` steps back: the motion since the filter's last frame is
        # the twist commanded latency + 1 steps ago
        f.predict(np.where(f.started[:, None], self._twists[:, 0], 0.0), self.dt)
        f.update(np.asarray(obs.current[:, -1], dtype=np.float64), np.asarray(obs.valid))
        T_now = f.T
        for j in range(1, self.latency + 1):
            T_now = se3_inv(se3_exp(self._twists[:, j] * self.dt)) @ T_now
        self._twists = np.concatenate([self._twists[:, 1:], np.zeros((B, 1, 6))], axis=1)
        return T_now

    def commanded(self, twist: np.ndarray) -> None:
        """This step's twist (B, 6) (m/s, rad/s), after `track`."""
        if self._twists is None:
            raise RuntimeError("commanded() before any track(): no step to record a twist for")
        twist = np.asarray(twist, dtype=np.float64)
        if twist.shape != (len(self._twists), 6):
            raise ValueError(f"twist must be ({len(self._twists)}, 6), got {twist.shape}")
        self._twists[:, -1] = twist


class FilteredPnPPBVS:
    """PnP-PBVS through `PoseKalman` with ViSP's adaptive gain (see the module doc).

    board: the TagBoard (or config or preset name) the corners come from; law: "paper" or
    "hybrid" (the laws of `policies.Expert`, with its board clearance); latency: frames
    between an exposure and the step reading it (the camera's); dt: the control period (s);
    the other parameters are `FILTER_DEFAULTS`'.
    Envs whose goal view or first frame cannot be solved get a zero twist. Reads no
    privileged field.

    The filter predicts with the twist this act() returned. Where the robot runs another one
    (a speed clamp, a joint that saturates), give it with `executed(twist)` after act(), or
    the estimate lags until the corners correct it; `VisibilityFilter` in front of it does
    so itself.
    """

    n_obs = 1

    def __init__(
        self,
        board=None,
        law: str = "paper",
        *,
        latency: int = 0,
        dt: float = DT,
        **params,
    ) -> None:
        from diffhead.sim.board import as_board  # the world's board; sim imports control

        if law not in LAWS:
            raise ValueError(f"unknown law {law!r}; choose one of {', '.join(LAWS)}")
        p = _filter_params(params, tuple(FILTER_DEFAULTS))
        a = p["gain_zero"] - p["gain_inf"]
        if abs(a) > 1e-12 and not p["gain_slope"] / a > 0:
            raise ValueError(
                "gain_slope must have the sign of gain_zero - gain_inf (the gain then moves "
                f"from gain_zero to gain_inf), got {p['gain_slope']} for "
                f"{p['gain_zero']} -> {p['gain_inf']}"
            )
        self.params = p
        self._board = as_board(board)
        self.law = law
        self._goal_poses = GoalPoses(self._board.corners)
        self.tracker = BoardTracker(self._board.corners, latency, dt, p)
        self.estimate: np.ndarray | None = None

    latency = property(lambda self: self.tracker.latency, doc="frames of camera latency")
    dt = property(lambda self: self.tracker.dt, doc="the control period (s)")
    filter = property(lambda self: self.tracker.filter, doc="its `PoseKalman`")

    @property
    def board(self) -> dict:
        return self._board.to_dict()

    @property
    def corners(self) -> np.ndarray:
        return self._board.corners

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.tracker.reset(mask)

    def unit_twist(self, P: np.ndarray, P_star: np.ndarray) -> np.ndarray:
        """The law at gain 1 on estimated corners P, P_star (B, N, 3) (as `Expert.twist`)."""
        if self.law == "paper":
            return pbvs_points(P, P_star, 1.0, clearance=BOARD_CLEARANCE)
        return hybrid_points(P, P_star, 1.0, HYBRID_IMAGE_WEIGHT, clearance=BOARD_CLEARANCE)

    def gain(self, x: np.ndarray) -> np.ndarray:
        p = self.params
        return adaptive_gain(x, p["gain_zero"], p["gain_inf"], p["gain_slope"])

    def act(self, obs: ServoObs) -> np.ndarray:
        corners = self._board.corners
        B = obs.batch_size
        T_now = self.tracker.track(obs)
        self.estimate = T_now  # the board in the camera now, as the law reads it
        T_db, ok_star = self._goal_poses(obs.desired)
        P, P_star = camera_points(T_now, corners), camera_points(T_db, corners)
        ready = self.tracker.started & ok_star
        twist = np.zeros((B, 6))
        if ready.any():
            unit = self.unit_twist(P[ready], P_star[ready])
            x = np.abs(P[ready] - P_star[ready]).max(axis=(1, 2))
            twist[ready] = self.gain(x)[:, None] * unit
        self.tracker.commanded(twist)
        return twist

    def executed(self, twist: np.ndarray) -> None:
        """The twists (B, 6) (m/s, rad/s) the robot ran this step, where they differ from
        what act() returned: the filter predicts the next frame from them."""
        self.tracker.commanded(twist)

    def __repr__(self) -> str:
        shown = ", ".join(f"{k}={v:g}" for k, v in self.params.items())
        return (
            f"FilteredPnPPBVS(tags={self._board.num_tags}, tag_size={self._board.tag_size}, "
            f"law={self.law!r}, latency={self.latency}, dt={self.dt}, {shown})"
        )


class CornerFilter:
    """A policy's observation filtered over frames: obs -> obs whose current corners are the
    board's corners projected at the `BoardTracker` estimate, for any policy that reads
    corners (`ServoPolicy.corner_filter`, `OnnxPolicy`).

    Why: a learned policy reads one frame, so a camera's per-frame jitter goes straight into its
    twist; the filter gives it what the filtered anchor's law reads (the same estimate), so
    a network trained on steady corners sees steady corners, and the comparison with the
    anchor is over the same frames, filtered.

    board: the TagBoard (or config or preset name) the corners come from; latency: the
    camera's frames of latency (the estimate is moved on by the twists commanded since, and
    the corners returned are those of the camera now); dt: the control period (s); params:
    `KALMAN_PARAMS` (defaults: `FILTER_DEFAULTS`). Only the last frame's corners change,
    and only where the corner is detected (`valid`) and the filter has an estimate; `desired`
    and every other field pass through. Reads observations of one frame (`n_obs` 1).

    Per step, `__call__(obs)` and then `commanded(twist)` with the twist executed (the policy
    calls it with the twist it returns; a robot that changes the twist calls it again).
    """

    def __init__(self, board=None, *, latency: int = 0, dt: float = DT, **params) -> None:
        from diffhead.sim.board import as_board

        self.params = _filter_params(params, KALMAN_PARAMS)
        self._board = as_board(board)
        self.tracker = BoardTracker(self._board.corners, latency, dt, self.params)

    def settings(self) -> dict:
        """Its arguments as JSON (the board aside): `CornerFilter(board, **settings())`."""
        return {"latency": self.tracker.latency, "dt": self.tracker.dt, **self.params}

    def reset(self, mask: np.ndarray | None = None) -> None:
        self.tracker.reset(mask)

    def commanded(self, twist: np.ndarray) -> None:
        self.tracker.commanded(twist)

    def __call__(self, obs: ServoObs) -> ServoObs:
        if obs.n_obs != 1:
            raise ValueError(
                f"the corner filter reads one frame per step, got observations of {obs.n_obs}"
            )
        T_now = self.tracker.track(obs)
        P = camera_points(T_now, self._board.corners)
        x = P[..., :2] / np.maximum(P[..., 2:], 1e-6)
        use = np.asarray(obs.valid, dtype=bool) & self.tracker.started[:, None]
        current = np.array(obs.current, copy=True)
        current[:, -1] = np.where(use[..., None], x.astype(current.dtype), current[:, -1])
        return replace(obs, current=current)

    def __repr__(self) -> str:
        shown = ", ".join(f"{k}={v:g}" for k, v in self.settings().items())
        return (
            f"CornerFilter(tags={self._board.num_tags}, tag_size={self._board.tag_size}, {shown})"
        )
