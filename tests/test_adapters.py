"""The corner encoder, the head decoders and ServoPolicy: action queue, masked reset, tag loss,
input checks, and strict safetensors checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from diffhead.adapters import DiffusionDecoder, RegressionDecoder, ServoPolicy, obs_to_tensors
from diffhead.adapters.policy import shipped_checkpoints
from diffhead.backbones import CornerEncoder
from diffhead.heads import DiffusionHead, RegressionHead
from diffhead.obs import ServoObs
from diffhead.sim import ServoEnv


def _obs(b: int = 3, n_obs: int = 1, seed: int = 0) -> ServoObs:
    env = ServoEnv(b, "A", n_obs=n_obs, seed=seed)
    return env.reset()


def _policy(
    head: str = "diffusion",
    horizon: int = 4,
    n_act: int | None = None,
    with_pose: bool = False,
    seed: int = 0,
) -> ServoPolicy:
    torch.manual_seed(seed)
    enc = CornerEncoder(with_pose=with_pose)
    if head == "diffusion":
        dec = DiffusionDecoder(DiffusionHead(enc.feature_dim, horizon=horizon, width=32, depth=1))
    else:
        dec = RegressionDecoder(RegressionHead(enc.feature_dim, horizon=horizon, width=32, depth=1))
    return ServoPolicy(enc, dec, n_act=n_act, seed=seed)


def _plan(policy: ServoPolicy, obs: ServoObs) -> np.ndarray:
    """The (B, H, 6) chunk a deterministic (regression) policy plans for obs, bypassing the spy."""
    with torch.no_grad():
        feature, _ = policy.encoder(obs_to_tensors(obs))
        return policy.decoder.codec.decode(policy.decoder.head.sample(feature)).double().numpy()


class CallSpy:
    """Wraps `decoder.sample` to record the batch size of every call (it still runs)."""

    def __init__(self, decoder) -> None:
        self.sizes: list[int] = []
        self.inner = decoder.sample
        decoder.sample = self

    def __call__(self, feature, generator=None):
        self.sizes.append(int(feature.shape[0]))
        return self.inner(feature, generator=generator)


# ---------------------------------------------------------------- CornerEncoder


def test_corner_encoder_is_current_frames_then_desired_paper_eq5():
    enc = CornerEncoder(n_points=4, n_obs=2, with_error=False)
    assert enc.feature_dim == 2 * 4 * (2 + 1) == 24
    assert CornerEncoder(with_error=False).feature_dim == 16  # the paper's 4 corners, one frame
    cur = torch.arange(2 * 2 * 4 * 2, dtype=torch.float32).view(2, 2, 4, 2)
    des = -1.0 - torch.arange(2 * 4 * 2, dtype=torch.float32).view(2, 4, 2)
    feature, state = enc({"current": cur, "desired": des})
    assert state is None and feature.shape == (2, 24)
    for i in range(2):
        # oldest frame first, corner by corner (x, y), then the desired corners
        assert feature[i, :8].tolist() == cur[i, 0].flatten().tolist()
        assert feature[i, 8:16].tolist() == cur[i, 1].flatten().tolist()
        assert feature[i, 16:].tolist() == des[i].flatten().tolist()
    assert enc.twist_scale({"current": cur}).tolist() == [[1.0] * 6] * 2
    valid = torch.tensor([[True] * 4, [True, False, True, True]])
    assert enc.can_act(valid).tolist() == [True, False]
    # the default appends features of the error state e = x_c - x_d (newest frame, eq. 4)
    with_error = CornerEncoder(n_points=4, n_obs=2)
    assert with_error.feature_dim > 24
    full, _ = with_error({"current": cur, "desired": des})
    assert full.shape == (2, with_error.feature_dim)
    assert full[:, :24].tolist() == feature.tolist()  # eq. 5 first, unchanged
    shift = torch.tensor([0.3, -0.2])  # same error, different corners
    moved, _ = with_error({"current": cur + shift, "desired": des + shift})
    torch.testing.assert_close(moved[:, 24:], full[:, 24:])
    other, _ = with_error({"current": cur, "desired": des + shift})
    assert not torch.allclose(other[:, 24:], full[:, 24:])


def test_corner_encoder_with_pose_appends_translation_and_two_rotation_columns():
    obs = obs_to_tensors(_obs(2))
    for with_error in (False, True):
        plain, _ = CornerEncoder(with_error=with_error)(obs)
        width = plain.shape[1]
        enc = CornerEncoder(with_error=with_error, with_pose=True)
        assert enc.feature_dim == width + 9
        feature, _ = enc(obs)
        assert feature.shape == (2, width + 9)
        torch.testing.assert_close(feature[:, :width], plain, rtol=0, atol=0)
        pose, tail = obs["pose"], feature[:, width:]
        torch.testing.assert_close(tail[:, 0:3], pose[:, :3, 3], rtol=0, atol=0)  # t
        torch.testing.assert_close(tail[:, 3:6], pose[:, :3, 0], rtol=0, atol=0)  # R column 0
        torch.testing.assert_close(tail[:, 6:9], pose[:, :3, 1], rtol=0, atol=0)  # R column 1
        with pytest.raises(ValueError, match="pose"):
            enc({k: v for k, v in obs.items() if k != "pose"})


@pytest.mark.parametrize(
    ("key", "shape", "match"),
    [
        ("current", (2, 1, 5, 2), "current"),
        ("current", (2, 2, 4, 2), "current"),
        ("current", (2, 4, 2), "current"),
        ("desired", (2, 4, 3), "desired"),
        ("desired", (3, 4, 2), "desired"),
    ],
)
def test_corner_encoder_bad_shapes_say_what_was_expected(key, shape, match):
    obs = {"current": torch.zeros(2, 1, 4, 2), "desired": torch.zeros(2, 4, 2)}
    obs[key] = torch.zeros(shape)
    with pytest.raises(ValueError, match=match):
        CornerEncoder()(obs)
    with pytest.raises(ValueError, match="n_points >= 1"):
        CornerEncoder(n_points=0)


def test_corner_encoder_rejects_nan():
    obs = {"current": torch.zeros(2, 1, 4, 2), "desired": torch.zeros(2, 4, 2)}
    obs["desired"][1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        CornerEncoder()(obs)


# ---------------------------------------------------------------- decoders


def test_decoders_shapes_and_loss_gradients():
    torch.manual_seed(0)
    feature = torch.randn(5, 16)
    target = torch.randn(5, 3, 6) * 0.3
    for dec in (
        DiffusionDecoder(DiffusionHead(16, horizon=3, width=32, depth=1)),
        RegressionDecoder(RegressionHead(16, horizon=3, width=32, depth=1)),
    ):
        assert dec.in_features == 16 and dec.horizon == 3
        chunk = dec(feature)
        assert chunk.shape == (5, 3, 6) and torch.isfinite(chunk).all()
        loss = dec.loss(feature, target)
        assert loss.dim() == 0 and torch.isfinite(loss)
        loss.backward()
        assert all(p.grad is not None for p in dec.parameters())
    twist_dec = DiffusionDecoder(DiffusionHead(16, width=32, depth=1), output="twist")
    assert twist_dec(feature).shape == (5, 6)
    assert torch.isfinite(twist_dec.loss(feature, target[:, 0]))  # (B, 6) target when H = 1


def test_decoders_reject_the_wrong_head_and_name_valid_outputs():
    with pytest.raises(TypeError, match="DiffusionHead"):
        DiffusionDecoder(RegressionHead(16, width=32, depth=1))
    with pytest.raises(TypeError, match="RegressionHead"):
        RegressionDecoder(DiffusionHead(16, width=32, depth=1))
    with pytest.raises(ValueError, match="action_dim=8"):
        DiffusionDecoder(DiffusionHead(16, action_dim=6, width=32, depth=1))
    with pytest.raises(ValueError, match="chunk, twist"):
        DiffusionDecoder(DiffusionHead(16, width=32, depth=1), output="first")


# ---------------------------------------------------------------- ServoPolicy: construction


def test_policy_default_n_act_is_half_the_horizon_and_checks_widths():
    assert _policy(horizon=8).n_act == 4
    assert _policy(horizon=1).n_act == 1
    with pytest.raises(ValueError, match=r"n_act must be in \[1, horizon=4\]"):
        _policy(horizon=4, n_act=5)
    dec = DiffusionDecoder(DiffusionHead(20, width=32, depth=1))
    enc = CornerEncoder()
    with pytest.raises(ValueError, match=f"20-d features but the encoder makes {enc.feature_dim}"):
        ServoPolicy(enc, dec)


# ---------------------------------------------------------------- ServoPolicy: act


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("desired", np.zeros((3, 5, 2)), "desired"),
        ("valid", np.ones((2, 4), dtype=bool), "valid"),
        ("current", np.zeros((3, 4, 2)), "current"),
        ("pose", np.zeros((3, 3, 3)), "pose"),
    ],
)
def test_act_rejects_a_wrong_shape(field, value, match):
    obs = _obs(3)
    setattr(obs, field, value)
    with pytest.raises(ValueError, match=match):
        _policy().act(obs)


def test_act_rejects_nan_wrong_points_wrong_history_and_non_obs():
    policy = _policy()
    obs = _obs(3)
    obs.current[1, 0, 2, 1] = np.nan
    with pytest.raises(ValueError, match="current contains NaN"):
        policy.act(obs)
    obs = _obs(3, n_obs=2)
    with pytest.raises(ValueError, match="n_obs=1 frames, got 2"):
        policy.act(obs)
    obs = _obs(3)
    five = ServoObs(np.zeros((3, 1, 5, 2)), np.zeros((3, 5, 2)), np.ones((3, 5), dtype=bool))
    with pytest.raises(ValueError, match="4 points per frame, got 5"):
        policy.act(five)
    with pytest.raises(TypeError, match="ServoObs"):
        policy.act(obs_to_tensors(obs))


@pytest.mark.parametrize("head", ["diffusion", "regression"])
def test_tag_not_found_gives_zero_twist_while_other_envs_act(head):
    policy = _policy(head, horizon=4, n_act=4)
    obs = _obs(3)
    lost = ServoObs(obs.current.copy(), obs.desired, obs.valid.copy())  # no privileged fields
    lost.valid[1] = False
    lost.current[1] = 0.0  # the env's convention for undetected points
    spy = CallSpy(policy.decoder)
    twist = policy.act(lost)
    assert twist.shape == (3, 6) and twist.dtype == np.float64 and np.isfinite(twist).all()
    assert np.all(twist[1] == 0.0)
    assert np.all(np.linalg.norm(twist[[0, 2]], axis=1) > 0)
    assert spy.sizes == [2]  # only the envs that see the tag sample a plan
    # a partly seen tag is not enough for the corner vector either
    lost.valid[2, 3] = False
    assert np.all(policy.act(lost)[[1, 2]] == 0.0)
    # once the tag is seen again, the env replans at once
    policy.act(obs)
    assert spy.sizes == [2, 2]  # envs 1 and 2 (env 0 still pops its 4-step queue)


def test_queue_samples_a_new_chunk_every_n_act_steps():
    horizon, n_act, b = 4, 2, 3
    policy = _policy("regression", horizon=horizon, n_act=n_act)
    spy = CallSpy(policy.decoder)
    env = ServoEnv(b, "A", seed=1)
    obs = env.reset()
    executed, planned = [], []
    for _ in range(6):
        planned.append(_plan(policy, obs))  # (B, H, 6)
        twist = policy.act(obs)
        executed.append(twist)
        obs, _ = env.step(twist)
    assert spy.sizes == [b, b, b]  # steps 0, 2, 4
    for t, twist in enumerate(executed):
        plan_step = t - t % n_act
        # step t executes action (t mod n_act) of the chunk planned at the last planning step
        np.testing.assert_allclose(twist, planned[plan_step][:, t % n_act], rtol=1e-6, atol=1e-7)
    assert not np.allclose(executed[1], planned[1][:, 0])  # not re-planned at step 1


def test_reset_mask_replans_only_the_masked_envs():
    policy = _policy("regression", horizon=4, n_act=2)
    spy = CallSpy(policy.decoder)
    env = ServoEnv(3, "A", seed=2)
    obs0 = env.reset()
    first = policy.act(obs0)
    obs1, _ = env.step(first)
    policy.reset(mask=np.array([False, True, False]))
    fresh, old = _plan(policy, obs1), _plan(policy, obs0)
    twist = policy.act(obs1)
    assert spy.sizes == [3, 1]
    np.testing.assert_allclose(twist[1], fresh[1, 0], rtol=1e-6, atol=1e-7)  # new plan
    np.testing.assert_allclose(twist[[0, 2]], old[[0, 2], 1], rtol=1e-6, atol=1e-7)  # queue
    policy.reset()  # all envs: the next act plans for everyone
    policy.act(obs1)
    assert spy.sizes == [3, 1, 3]


def test_reset_reseeds_sampling_so_rollouts_repeat():
    policy = _policy("diffusion", horizon=2, n_act=1)
    obs = _obs(4)
    a = [policy.act(obs) for _ in range(3)]
    assert not np.array_equal(a[0], a[1])  # fresh noise every plan
    policy.reset()
    b = [policy.act(obs) for _ in range(3)]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_policy_loss_trains_on_buffer_style_batches():
    policy = _policy("diffusion", horizon=2, with_pose=True)
    env = ServoEnv(8, "A", seed=3)
    obs = env.reset()
    batch = obs_to_tensors(obs)
    batch["expert"] = torch.as_tensor(env.expert_chunk(2), dtype=torch.float32)
    loss = policy.loss(batch)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    with pytest.raises(KeyError, match="expert"):
        policy.loss(obs_to_tensors(obs))


# ---------------------------------------------------------------- checkpoints


def test_save_load_round_trip_is_bit_exact_and_acts_identically(tmp_path):
    policy = _policy("diffusion", horizon=4, n_act=2, with_pose=True, seed=7)
    weights, config = policy.save(tmp_path / "pol")
    assert weights.name == "pol.safetensors" and config.name == "pol.json"
    loaded = ServoPolicy.load(tmp_path / "pol")
    assert (loaded.n_act, loaded.horizon, loaded.seed) == (2, 4, 7)
    assert loaded.encoder.with_pose and isinstance(loaded.decoder, DiffusionDecoder)
    ref, got = policy.state_dict(), loaded.state_dict()
    assert ref.keys() == got.keys()
    for k in ref:
        assert ref[k].dtype == got[k].dtype and torch.equal(ref[k], got[k]), k
    env_a, env_b = ServoEnv(4, "A", seed=5), ServoEnv(4, "A", seed=5)
    obs_a, obs_b = env_a.reset(), env_b.reset()
    policy.reset()
    loaded.reset()
    for _ in range(5):
        ta, tb = policy.act(obs_a), loaded.act(obs_b)
        np.testing.assert_array_equal(ta, tb)
        obs_a, _ = env_a.step(ta)
        obs_b, _ = env_b.step(tb)


def _edit(path, change) -> None:
    tensors = load_file(str(path))
    change(tensors)
    save_file(tensors, str(path))


def test_load_rejects_missing_and_extra_keys_naming_them(tmp_path):
    policy = _policy("regression")
    weights, _ = policy.save(tmp_path / "pol")
    dropped = sorted(load_file(str(weights)))[0]
    _edit(weights, lambda t: t.pop(dropped))
    with pytest.raises(ValueError, match=f"missing keys: {dropped}"):
        ServoPolicy.load(tmp_path / "pol")
    policy.save(tmp_path / "pol")
    _edit(weights, lambda t: t.update({"decoder.extra.weight": torch.zeros(2)}))
    with pytest.raises(ValueError, match="unexpected keys: decoder.extra.weight"):
        ServoPolicy.load(tmp_path / "pol")
    policy.save(tmp_path / "pol")
    key = sorted(load_file(str(weights)))[-1]
    _edit(weights, lambda t: t.update({key: torch.zeros(3, 3, 3)}))
    with pytest.raises(ValueError, match=f"shape mismatches: {key}"):
        ServoPolicy.load(tmp_path / "pol")


def test_load_of_an_unknown_name_lists_the_shipped_checkpoints():
    with pytest.raises(FileNotFoundError, match="shipped: ") as err:
        ServoPolicy.load("no-such-policy")
    message = str(err.value)
    assert "no-such-policy" in message
    shipped = shipped_checkpoints()
    assert all(name in message for name in shipped)
    if not shipped:
        assert "shipped: none" in message


def test_load_refuses_a_config_that_is_not_a_policy(tmp_path):
    head = DiffusionHead(16, width=32, depth=1)
    head.save(tmp_path / "head")
    with pytest.raises(ValueError, match="not a policy config"):
        ServoPolicy.load(tmp_path / "head")
