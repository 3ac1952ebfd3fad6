"""Shared test set-up: one intra-op thread (small ops are much faster on a contended machine,
and results do not depend on the thread count), the hypothesis profiles, and the fixtures that
several test files use: seeded observations, a tiny corner policy, seeded rollouts, a rendered
scene, and the official CNS weights (skipped when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from diffhead.adapters import DiffusionDecoder, RegressionDecoder, ServoPolicy
from diffhead.backbones import CornerEncoder
from diffhead.heads import DiffusionHead, RegressionHead
from diffhead.obs import ServoObs
from diffhead.sim import ServoEnv
from diffhead.sim.board import as_board

torch.set_num_threads(1)

# Property-based tests (hypothesis, the `dev` extra): a small budget by default, for CI; set
# HYPOTHESIS_PROFILE=nightly for at least 2000 generated cases per property.
try:
    from hypothesis import settings
except ImportError:  # the property tests skip themselves without it
    pass
else:
    settings.register_profile("ci", max_examples=30, deadline=None, print_blob=True)
    settings.register_profile("nightly", max_examples=2000, deadline=None, print_blob=True)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

ROOT = Path(__file__).resolve().parents[1]

CNS_WEIGHTS = Path(
    os.environ.get("DIFFHEAD_CNS_WEIGHTS", ROOT.parent / "shared" / "cns" / "cns_state_dict.pth")
)
"""The official CNS release weights (`cns_state_dict.pth`, see ../shared/cns/README.md): an
oracle users do not have. Set DIFFHEAD_CNS_WEIGHTS to read them from elsewhere."""

BOARDS = {4: None, 16: "grid2x2"}
"""The board `servo_obs` builds for n_points: the default single tag, or the 2 x 2 tag grid."""


@pytest.fixture(scope="session")
def cns_weights() -> Path:
    """The path of the official CNS weights; the test is skipped when the file is absent."""
    if not CNS_WEIGHTS.is_file():
        pytest.skip(f"{CNS_WEIGHTS} absent")
    return CNS_WEIGHTS


@pytest.fixture
def servo_obs():
    """make(b, n_obs=1, n_points=4, seed=0) -> the first ServoObs of a seeded Set-A ServoEnv of
    b envs: current (b, n_obs, n_points, 2), privileged fields filled. n_points is 4 (one tag)
    or 16 (the grid2x2 board)."""

    def make(b: int, n_obs: int = 1, n_points: int = 4, seed: int = 0) -> ServoObs:
        if n_points not in BOARDS:
            raise ValueError(f"n_points must be one of {sorted(BOARDS)}, got {n_points}")
        return ServoEnv(b, "A", board=BOARDS[n_points], n_obs=n_obs, seed=seed).reset()

    return make


@pytest.fixture
def blank_obs():
    """make(b, n_obs=1, n_points=4, **fields) -> a ServoObs with every coordinate 0 (float64)
    and every point valid, no privileged fields; `fields` replace any of them (as given, so a
    bad value reaches the ServoObs constructor unchanged)."""

    def make(b: int, n_obs: int = 1, n_points: int = 4, **fields) -> ServoObs:
        blank = {
            "current": np.zeros((b, n_obs, n_points, 2)),
            "desired": np.zeros((b, n_points, 2)),
            "valid": np.ones((b, n_points), bool),
        }
        return ServoObs(**{**blank, **fields})

    return make


@pytest.fixture
def tiny_policy():
    """make(objective="flow", horizon=4, n_act=None, with_pose=False, seed=0, **head) -> a
    ServoPolicy of a CornerEncoder and a width-32, depth-1 head (objective "regression": a
    RegressionHead), built after torch.manual_seed(seed); `head` goes to the DiffusionHead.
    with_pose="pnp": the pose the encoder estimates from the corners of the default tag;
    "pnp-error": that pose plus its error features (`with_pose_error`, rotation as the angle)."""

    def make(
        objective: str = "flow",
        horizon: int = 4,
        n_act: int | None = None,
        with_pose: bool | str = False,
        seed: int = 0,
        **head,
    ) -> ServoPolicy:
        torch.manual_seed(seed)
        pnp = with_pose in ("pnp", "pnp-error")
        enc = CornerEncoder(
            with_pose=bool(with_pose),
            pose_points=as_board(None).corners if pnp else None,
            with_pose_error=with_pose == "pnp-error",
        )
        if objective == "regression":
            dec = RegressionDecoder(
                RegressionHead(enc.feature_dim, horizon=horizon, width=32, depth=1, **head)
            )
        else:
            dec = DiffusionDecoder(
                DiffusionHead(
                    enc.feature_dim,
                    horizon=horizon,
                    objective=objective,
                    width=32,
                    depth=1,
                    **head,
                )
            )
        return ServoPolicy(enc, dec, n_act=n_act, seed=seed)

    return make


@pytest.fixture
def rollout():
    """run(policy, b, steps=6, reset_at=None, seed=5) -> twists (steps, b, 6) of `steps` act()
    calls on a seeded Set-A env, after policy.reset(); env 0 alone restarts its episode at step
    `reset_at`. For comparing two execution paths (eager, compiled, ONNX, a reloaded checkpoint)
    of one policy on the same observations."""

    def run(
        policy, b: int, steps: int = 6, reset_at: int | None = None, seed: int = 5
    ) -> np.ndarray:
        env = ServoEnv(b, "A", seed=seed)
        obs = env.reset()
        policy.reset()
        out = []
        for k in range(steps):
            if k == reset_at:
                policy.reset(np.arange(b) == 0)
            twist = policy.act(obs)
            out.append(twist)
            obs, _ = env.step(twist)
        return np.stack(out)

    return run


@pytest.fixture(scope="module")
def scene():
    """A PyBulletScene of the default tag and camera, one per test module (needs the sim
    extra: the modules that use it importorskip pybullet and cv2 first)."""
    from diffhead.sim import Camera, PyBulletScene, TagBoard

    with PyBulletScene(TagBoard(), Camera()) as s:
        yield s
