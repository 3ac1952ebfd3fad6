"""Collection: batched envs + a copy of the policy; every visited state gets an expert label.

A `Collector` owns the world and a policy copy and exchanges only plain data with the learner
(`collect() -> transitions`, `load_weights(state_dict)`), so a distributed engine can host many
collectors (e.g. Ray actors) feeding one learner.
"""

from __future__ import annotations

import numpy as np
import torch

from diffhead.control.pnp import GoalPoses, board_poses, camera_points
from diffhead.geometry import se3_exp, se3_inv
from diffhead.obs import ServoObs
from diffhead.sim.rollout import SUCCESS_RE, SUCCESS_TE, Rollout

__all__ = ["SUCCESS_RE", "SUCCESS_TE", "Collector", "observed_expert_chunk", "transition_specs"]


def transition_specs(n_obs: int, n_points: int, horizon: int, dtype: str = "float32") -> dict:
    """ReplayBuffer specs of one labelled frame (`dtype` storage, the trained policy's: a
    float64 policy learns from float64 frames; `valid` bool)."""
    return {
        "current": ((n_obs, n_points, 2), dtype),
        "desired": ((n_points, 2), dtype),
        "valid": ((n_points,), "bool"),
        "pose": ((4, 4), dtype),
        "points_star": ((n_points, 3), dtype),
        "distance": ((), dtype),
        "expert": ((horizon, 6), dtype),
    }


def _frame(obs: ServoObs, expert: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "current": obs.current,
        "desired": obs.desired,
        "valid": obs.valid,
        "pose": obs.pose,
        "points_star": obs.points_star,
        "distance": obs.distance,
        "expert": expert,
    }


class Collector:
    """Acts in `env` with `policy` (or the expert), labels each state with `expert_chunk`.

    Args:
        env: a `ServoEnv` (any batched world with the same reset/step/expert_chunk interface).
        policy: the student, a `ServoPolicy` copy for online training (each frame is stored
            as its `observe` gives it, which `act(..., observed=True)` then reads), or None
            to let the expert drive every env (static datasets).
        horizon: H, length of the expert twist chunk stored with each frame.
        expert_fraction: probability that a new episode is driven by the expert rather than the
            student (keeps expert-quality states near the goal in the buffer early on).
        seed: seeds the env and the expert/student draw of every episode.
        observed_teacher_radius: metres; states whose camera is truly closer than this to its
            goal are labelled by the env's expert law on the PnP estimate of the observed
            corners of both views (`observed_expert_chunk`, what `pnp-hybrid` does) instead
            of the true points. 0 (default): every label from the true state.

    Why the observed teacher: near the goal the true error is smaller than what a noisy view
    can resolve, so true-state labels there are, to the student, noise around an attenuated
    mean, and it learns to stop short of the goal it sees. The same law on what it sees is a
    function of its input, which drives the observed error to zero as the classical
    controller does. Far from the goal the true-state expert keeps its advantage.

    A residual policy (`ServoPolicy(residual=...)`, whose act() adds an image-only law to its
    network's plan) stores as its label the expert's chunk minus that law's chunk rolled from
    the same observed views (`observed_expert_chunk`), so the network learns the correction
    act() adds; inside `observed_teacher_radius` that correction is zero. Expert-driven
    episodes still follow the expert's own twist.

    Episodes restart on feature loss, timeout, or success (TE < 1 mm and RE < 0.1 deg).
    """

    def __init__(
        self,
        env,
        policy=None,
        *,
        horizon: int = 1,
        expert_fraction: float = 0.1,
        seed: int = 0,
        observed_teacher_radius: float = 0.0,
    ) -> None:
        if not (np.isfinite(observed_teacher_radius) and observed_teacher_radius >= 0):
            raise ValueError(
                f"observed_teacher_radius must be metres >= 0, got {observed_teacher_radius!r}"
            )
        self.env, self.policy, self.horizon = env, policy, int(horizon)
        self.observed_teacher_radius = float(observed_teacher_radius)
        self.residual_base = getattr(policy, "residual_base", None)
        self._goal_poses = None  # the goal views' PnP, kept across steps once needed
        self.obs = env.reset(seed=seed)
        if policy is not None:
            policy.reset()
        fraction = 1.0 if policy is None else expert_fraction
        self.rollout = Rollout(env, fraction, np.random.default_rng(seed))

    # the episode counters and draws live in `rollout` (diffhead.sim.rollout.Rollout)
    by_expert = property(lambda self: self.rollout.by_expert, doc="(B,) bool: expert drives")
    expert_fraction = property(lambda self: self.rollout.expert_fraction)
    episodes = property(lambda self: self.rollout.episodes, doc="episodes ended so far")
    successes = property(lambda self: self.rollout.successes)
    feature_losses = property(lambda self: self.rollout.feature_losses)

    def load_weights(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Take the learner's latest weights; NaN or inf weights raise FloatingPointError
        (training diverged) rather than an error from deep inside the policy's decoder."""
        bad = [
            k
            for k, v in state_dict.items()
            if v.is_floating_point() and not bool(torch.isfinite(v).all())
        ]
        if bad:
            raise FloatingPointError(
                f"training diverged: the learner's weights hold NaN or inf ({', '.join(bad)})"
            )
        self.policy.load_state_dict(state_dict)

    def collect(self, steps: int = 1) -> dict[str, np.ndarray]:
        """Run `steps` control steps in every env; returns steps * B labelled frames."""
        frames = []
        for _ in range(steps):
            label = self.env.expert_chunk(self.horizon)
            seen = self.obs if self.policy is None else self.policy.observe(self.obs)
            stored = self._observed_labels(label, seen)
            frames.append(_frame(seen, stored))
            twist = label[:, 0].copy()
            if self.policy is not None and not self.by_expert.all():
                student = self.policy.act(seen, observed=True)
                twist[~self.by_expert] = student[~self.by_expert]
            if self.policy is not None:
                self.policy.executed(twist)  # a corner filter predicts from what ran
            self.obs, _, restart = self.rollout.step(twist)
            if self.policy is not None and restart.any():
                self.policy.reset(mask=restart)
        return {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}

    def _observed_labels(self, label: np.ndarray, seen: ServoObs) -> np.ndarray:
        """The labels to store for the expert's chunks `label` (B, H, 6), which it edits in
        place, given the step's observation as the policy reads it (`seen`: its corner
        filter's corners where it has one): rows within `observed_teacher_radius` of their
        goal (true TE) whose views PnP solves become the observed chunk, and a residual
        policy stores label minus it.

        One `observed_expert_chunk` per step serves both, on the rows that need it: every env
        for a residual policy (its law's, so the stored correction is exactly zero inside the
        radius), else the near ones (the env's expert law)."""
        base, env = self.residual_base, self.env
        if base is None and self.observed_teacher_radius == 0:
            return label  # the plain run: nothing to solve
        near = env.info()["te"] < self.observed_teacher_radius
        if base is not None:
            rows, law, corners = np.arange(env.num_envs), base.expert, base.corners
        elif near.any():
            rows, law, corners = np.flatnonzero(near), env.expert_policy, env.board.corners
        else:
            return label
        if self._goal_poses is None:
            self._goal_poses = GoalPoses(corners)
        T_db, ok_star = self._goal_poses(seen.desired)
        goal = T_db[rows], ok_star[rows]
        chunk, solved = observed_expert_chunk(seen, rows, law, corners, self.horizon, env.dt, goal)
        take = solved & near[rows]
        label[rows[take]] = chunk[take]
        return label if base is None else label - chunk  # unsolved rows: the law's twist is 0


def observed_expert_chunk(
    obs: ServoObs,
    rows: np.ndarray,
    law,
    corners: np.ndarray,
    h: int,
    dt: float,
    goal: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The expert law rolled h steps from the board's PnP estimate in the observed views.

    obs: the env's observation (normalized corners; the last frame of `current` is used);
    rows: (R,) env indices; law: an object with `twist(P, P_star)` on (R, N, 3) camera-frame
    points (the env's `expert_policy`); corners: (N, 3) the board's corners (metres); dt: s.
    The current view's pose T_cb is estimated from its detected corners and the goal's from
    all of its corners (`control.pnp.board_poses`); step k applies the law to the estimated
    points and moves the estimate as the camera would move, T_cb <- exp(xi_k dt)^-1 T_cb,
    so chunk[:, 0] is `PnPPBVS(law)`'s twist. goal: the goal views' (T_db, solved) of the
    rows when the caller keeps them (`control.pnp.GoalPoses`), else solved here. Returns chunk
    (R, h, 6) (zeros where unsolved) and solved (R,) bool.
    """
    x = obs.current[rows, -1]
    if goal is None:
        goal = board_poses(obs.desired[rows], np.ones(x.shape[:2], dtype=bool), corners)
    T_db, ok_star = goal
    # `board_poses` keeps this solve: the student's pose encoder and a residual policy's law
    # reuse it for the same view
    T_cb, ok = board_poses(x, obs.valid[rows], corners)
    solved = ok & ok_star
    chunk = np.zeros((len(rows), int(h), 6))
    T_cb, T_db = T_cb[solved], T_db[solved]
    P_star = camera_points(T_db, corners)
    for k in range(int(h)):
        if not solved.any():
            break
        xi = law.twist(camera_points(T_cb, corners), P_star)
        chunk[solved, k] = xi
        T_cb = se3_inv(se3_exp(xi * dt)) @ T_cb
    return chunk, solved
