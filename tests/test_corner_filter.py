"""The corner filter (`control.filtered.CornerFilter`, `ServoPolicy.corner_filter`): a policy's
current corners replaced by the board's projection at the Kalman estimate, fed the twists
executed, in the policy, its checkpoint, `OnnxPolicy`, the collector and TrainConfig."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from diffhead.adapters import ServoPolicy
from diffhead.control.filtered import CornerFilter, FilteredPnPPBVS
from diffhead.obs import ServoObs
from diffhead.sim import ServoEnv
from diffhead.train import TrainConfig
from diffhead.train.collect import Collector


def _true_corners(obs: ServoObs) -> np.ndarray:
    """(B, N, 2) the exact normalized corners, from the privileged camera-frame points."""
    return obs.points[..., :2] / obs.points[..., 2:]


def test_a_still_camera_sees_the_noise_averaged_down_over_frames():
    env = ServoEnv(16, "B", seed=3, observation="gaussian:1:0")
    obs = env.reset()
    f = CornerFilter()
    raw, filtered = [], []
    for _ in range(30):  # the camera holds still: the twist commanded is zero
        out = f(obs)
        f.commanded(np.zeros((16, 6)))
        raw.append(obs.current[:, -1] - _true_corners(obs))
        filtered.append(out.current[:, -1] - _true_corners(obs))
        obs, _ = env.step(np.zeros((16, 6)))
    raw_rms = np.sqrt(np.mean(np.square(raw[-10:])))
    filtered_rms = np.sqrt(np.mean(np.square(filtered[-10:])))
    assert filtered_rms < 0.35 * raw_rms
    assert np.sqrt(np.mean(np.square(filtered[0]))) > filtered_rms  # it averages over time


def test_exact_corners_come_back_exact_and_everything_else_passes_through():
    env = ServoEnv(4, "A", seed=1)
    obs = env.reset()
    f = CornerFilter()
    for _ in range(3):
        out = f(obs)
        np.testing.assert_allclose(out.current, obs.current, atol=1e-9, rtol=0)
        assert out.desired is obs.desired and out.valid is obs.valid
        assert out.points is obs.points and out.pose is obs.pose
        twist = FilteredPnPPBVS(law="hybrid").act(obs)
        f.commanded(twist)
        obs, _ = env.step(twist)


def test_undetected_corners_and_envs_without_an_estimate_keep_their_values():
    env = ServoEnv(3, "A", seed=2, observation="gaussian:1:0")
    obs = env.reset()
    valid = obs.valid.copy()
    valid[0, 0] = False
    valid[1] = False  # no corner at all: the filter cannot start
    current = obs.current.copy()
    current[0, -1, 0] = current[1, -1] = 0.0
    obs = replace(obs, current=current, valid=valid)
    out = CornerFilter()(obs)
    assert np.all(out.current[0, -1, 0] == 0.0) and np.all(out.current[1] == 0.0)
    assert not np.allclose(out.current[2], obs.current[2])  # a started env is filtered


def test_latency_moves_the_estimate_on_by_the_twists_commanded_since():
    env = ServoEnv(2, "A", seed=4)
    obs = env.reset()
    twist = np.tile([0.02, 0.0, 0.01, 0.0, 0.05, 0.0], (2, 1))
    f0, f1 = CornerFilter(latency=0), CornerFilter(latency=1)
    a, b = f0(obs), f1(obs)
    f0.commanded(twist), f1.commanded(twist)
    np.testing.assert_allclose(a.current, b.current, atol=1e-9)
    a, b = f0(obs), f1(obs)  # the same frame again, now one step old for the late camera
    assert not np.allclose(a.current, b.current, atol=1e-6)


def test_bad_settings_and_observations_are_refused():
    with pytest.raises(ValueError, match="unknown filter parameters.*gain_zero"):
        CornerFilter(gain_zero=4.0)  # the anchor's gain: not the filter's
    with pytest.raises(ValueError, match="latency must be an int"):
        CornerFilter(latency=-1)
    with pytest.raises(ValueError, match="corner_std must be a number >= 0"):
        CornerFilter(corner_std=-1e-3)
    with pytest.raises(ValueError, match="must be a number, got 'x'"):
        CornerFilter(q_t="x")
    f = CornerFilter()
    with pytest.raises(RuntimeError, match="before any track"):
        f.commanded(np.zeros((1, 6)))
    obs = ServoEnv(2, "A", seed=0, n_obs=2).reset()
    with pytest.raises(ValueError, match="one frame per step, got observations of 2"):
        f(obs)
    obs = ServoEnv(2, "A", seed=0).reset()
    f(obs)
    with pytest.raises(ValueError, match=r"twist must be \(2, 6\)"):
        f.commanded(np.zeros((3, 6)))


def test_a_policy_with_a_corner_filter_acts_on_the_filtered_corners(tiny_policy):
    plain = tiny_policy("shortcut", n_act=1, with_pose="pnp-error")
    filtered = tiny_policy("shortcut", n_act=1, with_pose="pnp-error")
    filtered.corner_filter = {"latency": 1}
    reference = CornerFilter(latency=1)
    env = ServoEnv(3, "B", seed=6, observation="gaussian:1:0")
    obs = env.reset()
    plain.reset(), filtered.reset()
    for k in range(5):
        if k == 3:
            filtered.reset(np.arange(3) == 0)
            reference.reset(np.arange(3) == 0)
        expected = plain.act(reference(obs))
        twist = filtered.act(obs)
        np.testing.assert_allclose(twist, expected, atol=1e-12, rtol=0)
        executed = 0.5 * twist  # a robot that runs half of it, and says so
        filtered.executed(executed)
        reference.commanded(executed)
        obs, _ = env.step(executed)


def test_the_corner_filter_is_a_deployment_setting_saved_loaded_and_overridden(
    tmp_path, tiny_policy
):
    policy = tiny_policy("shortcut", n_act=1, with_pose="pnp-error")
    with pytest.raises(TypeError, match="corner_filter must be None or a dict"):
        policy.corner_filter = "kf"
    with pytest.raises(ValueError, match="unknown filter parameters"):
        policy.corner_filter = {"q": 1.0}
    policy.corner_filter = {"latency": 2, "q_motion": 0.1}
    assert policy.deploy_settings()["corner_filter"]["latency"] == 2
    policy.save(tmp_path / "p")
    loaded = ServoPolicy.load(tmp_path / "p")
    assert loaded.corner_filter == policy.corner_filter
    assert ServoPolicy.load(tmp_path / "p", corner_filter=None).corner_filter is None
    assert ServoPolicy.load("default").corner_filter is None  # the shipped default: unfiltered
    two = tiny_policy("flow")
    two.encoder.n_obs = 2
    with pytest.raises(ValueError, match="one frame"):
        two.corner_filter = {}


def test_onnx_policy_runs_the_recorded_corner_filter_as_the_torch_policy(
    tmp_path, rollout, tiny_policy
):
    pytest.importorskip("onnxruntime")
    from diffhead.deploy import OnnxPolicy

    inner = tiny_policy("shortcut", n_act=1, with_pose="pnp-error")
    policy = ServoPolicy.from_config({**inner.config(), "residual": "pnp-hybrid"})
    policy.load_state_dict(inner.state_dict())
    policy.corner_filter = {"latency": 1}
    onnx_policy = OnnxPolicy(policy.export_onnx(tmp_path / "p.onnx"), expect=policy, noise="torch")
    assert onnx_policy.corner_filter is not None
    torch_twists = rollout(policy, 3, reset_at=2)
    np.testing.assert_allclose(rollout(onnx_policy, 3, reset_at=2), torch_twists, atol=1e-5)
    policy.corner_filter = None
    assert not np.allclose(torch_twists, rollout(policy, 3, reset_at=2), atol=1e-5)


def test_the_collector_stores_filtered_corners_and_feeds_the_filter_what_ran(tiny_policy):
    policy = tiny_policy("shortcut", n_act=1, with_pose="pnp-error")
    policy.corner_filter = {}
    env = ServoEnv(8, "B", seed=7, observation="gaussian:1:0")
    collector = Collector(env, policy, expert_fraction=1.0, seed=7)  # the expert drives all
    stored, raw = [], []
    for _ in range(12):
        true = _true_corners(collector.obs)
        raw.append(collector.obs.current[:, -1] - true)
        stored.append(collector.collect(1)["current"][:, -1] - true)
    # fed the expert's twists (act() never runs), the stored corners beat the raw ones while
    # the camera moves (a filter predicting a still camera is centimetres off instead)
    rms = [np.sqrt(np.mean(np.square(e[-4:]))) for e in (stored, raw)]
    assert rms[0] < 0.8 * rms[1]


def test_train_config_takes_a_corner_filter_for_online_runs_of_one_frame():
    cfg = TrainConfig(corner_filter={"latency": 1})
    assert TrainConfig.from_dict(cfg.to_dict()).corner_filter == {"latency": 1}
    with pytest.raises(ValueError, match="online runs of one frame"):
        TrainConfig(corner_filter={}, static=True)
    with pytest.raises(ValueError, match="online runs of one frame"):
        TrainConfig(corner_filter={}, n_obs=2)
    with pytest.raises(ValueError, match="unknown filter parameters"):
        TrainConfig(corner_filter={"speed": 1})
    with pytest.raises(ValueError, match="must be None or a dict"):
        TrainConfig(corner_filter="kf")


def test_the_visibility_filter_tells_a_filtered_policy_the_twist_it_passed_on():
    from diffhead.control import VisibilityFilter

    anchor = FilteredPnPPBVS(law="paper")
    returned = []
    act = anchor.act
    anchor.act = lambda o: returned.append(act(o)) or returned[-1]
    wrapped = VisibilityFilter(anchor)
    env = ServoEnv(16, "C", seed=8)
    obs = env.reset()
    changed = False
    for _ in range(10):
        twist = wrapped.act(obs)
        np.testing.assert_array_equal(anchor.tracker._twists[:, -1], twist)  # what ran
        changed |= not np.allclose(twist, returned[-1])
        obs, _ = env.step(twist)
    assert changed  # the filter did change some of the anchor's twists in these episodes
