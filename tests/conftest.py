"""Shared test set-up: one intra-op thread (small ops are much faster on a contended machine,
and results do not depend on the thread count)."""

import os

import numpy as np
import pytest
import torch

from diffhead.sim import ServoEnv

torch.set_num_threads(1)

# Property-based tests (hypothesis, the `dev` extra): a small budget by default, for CI; set
# HYPOTHESIS_PROFILE=nightly for at least 2000 generated cases per property.
try:
    from hypothesis import settings
except ImportError:  # the fuzz tests skip themselves without it
    pass
else:
    settings.register_profile("ci", max_examples=30, deadline=None, print_blob=True)
    settings.register_profile("nightly", max_examples=2000, deadline=None, print_blob=True)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture
def rollout():
    """run(policy, b, steps=6, reset_at=None) -> twists (steps, b, 6) of `steps` act() calls on
    a seeded Set-A env; env 0 alone restarts its episode at step `reset_at`. For comparing two
    execution paths (eager, compiled, ONNX) of one policy on the same observations."""

    def run(policy, b: int, steps: int = 6, reset_at: int | None = None) -> np.ndarray:
        env = ServoEnv(b, "A", seed=5)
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
