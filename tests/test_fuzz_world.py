"""Property-based fuzzing of the codec, the heads, the world and the image entries.

As in test_fuzz.py: each entry either works and returns finite values, or raises one of its
documented exception types with a message that names the argument. Case counts come from
the hypothesis profile (tests/conftest.py).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from diffhead.codec import VelocityCodec  # noqa: E402
from diffhead.heads import DiffusionHead, RegressionHead  # noqa: E402
from diffhead.sim import Camera, ServoEnv, TagBoard  # noqa: E402

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


@given(hnp.arrays(np.float64, st.tuples(st.integers(1, 3), st.just(6)), elements=FLOATS))
def test_codec_encodes_any_twist_finitely_or_refuses_it(twist):
    codec = VelocityCodec()
    t = torch.from_numpy(twist)
    try:
        action = codec.encode(t)
    except ValueError as err:
        assert "finite" in str(err) or "twist" in str(err)
        assert not np.all(np.isfinite(twist))
        return
    assert torch.isfinite(action).all() and action.abs().max() <= 1.0 + 1e-6
    back = codec.decode(action)
    assert torch.isfinite(back).all()


@given(hnp.arrays(np.float32, st.tuples(st.integers(1, 3), st.just(8)), elements=FLOATS))
def test_codec_decodes_any_finite_action_into_the_speed_bounds(action):
    codec = VelocityCodec()
    try:
        twist = codec.decode(torch.from_numpy(action))
    except ValueError as err:
        assert "finite" in str(err) or "action" in str(err)
        assert not np.all(np.isfinite(action))
        return
    assert torch.isfinite(twist).all()
    speed = torch.linalg.vector_norm(twist.reshape(-1, 2, 3), dim=-1)
    assert (speed <= max(codec.m_max) * (1 + 1e-5)).all()


@settings(suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(
    kind=st.sampled_from(["flow", "ddpm", "regression"]),
    cond=hnp.arrays(np.float32, st.tuples(st.integers(1, 2), st.just(4)), elements=FLOATS),
)
def test_heads_sample_in_the_clip_from_any_condition(kind, cond):
    torch.manual_seed(0)
    if kind == "regression":
        head = RegressionHead(4, horizon=2, width=16, depth=1)
    else:
        head = DiffusionHead(4, horizon=2, objective=kind, width=16, depth=1, steps=2)
    try:
        out = head.sample(torch.from_numpy(cond), generator=torch.Generator().manual_seed(0))
    except ValueError as err:
        assert "cond" in str(err) and not np.all(np.isfinite(cond))
        return
    assert out.shape == (len(cond), 2, 8)
    assert torch.isfinite(out).all() and out.abs().max() <= 1.0


@settings(suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(
    twist=hnp.arrays(np.float64, (2, 6), elements=st.floats(-1e6, 1e6) | FLOATS),
    seed=st.integers(0, 2**31 - 1),
)
def test_env_step_with_any_twist_is_finite_or_refused_naming_the_twist(twist, seed):
    env = ServoEnv(2, "A", seed=seed)
    env.reset()
    try:
        obs, info = env.step(twist)
    except ValueError as err:
        assert "twist" in str(err)
        return
    assert np.all(np.isfinite(obs.current)) and np.all(np.isfinite(obs.desired))
    assert info["steps"].tolist() == [1, 1]
    assert info["done"].dtype == bool


@settings(suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(
    shape=st.sampled_from([(480, 640), (480, 640, 3), (480, 640, 4), (240, 320, 3), (480,)]),
    dtype=st.sampled_from([np.uint8, np.float32, np.int16]),
    fill=st.integers(0, 255),
)
def test_image_entries_take_any_frame_or_refuse_it_naming_the_image(shape, dtype, fill):
    pytest.importorskip("cv2")
    from diffhead.sim import ImageObserver
    from diffhead.sim.detect import TagDetector

    image = np.full(shape, fill, dtype=dtype)
    board = TagBoard()
    try:
        corners, valid = TagDetector(board).detect_points(image)
    except ValueError as err:
        assert "image" in str(err)
    else:
        assert corners.shape == (4, 2) and valid.dtype == bool and not valid.any()
    observer = ImageObserver(Camera(), board)
    with pytest.raises((ValueError, RuntimeError), match="frame|image|set_goal"):
        observer.set_goal(image)
