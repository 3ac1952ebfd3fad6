"""`ServoPolicy.compile`: the traced sample-and-decode gives the eager twists for the same noise,
and refuses (never silently falls back) when the batch size, dtype or sampling plan change."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffhead.adapters import DiffusionDecoder, RegressionDecoder, ServoPolicy
from diffhead.backbones import CornerEncoder
from diffhead.heads import DiffusionHead, RegressionHead
from diffhead.sim import ServoEnv


def _policy(objective: str = "flow", seed: int = 0, **head) -> ServoPolicy:
    torch.manual_seed(seed)
    enc = CornerEncoder()
    if objective == "regression":
        dec = RegressionDecoder(RegressionHead(enc.feature_dim, horizon=4, width=32, depth=1))
    else:
        dec = DiffusionDecoder(
            DiffusionHead(
                enc.feature_dim, horizon=4, objective=objective, width=32, depth=1, **head
            )
        )
    return ServoPolicy(enc, dec, n_act=2, seed=seed)


@pytest.mark.parametrize(
    ("objective", "head"),
    [
        ("flow", {}),
        ("ddpm", {}),
        ("shortcut", {}),
        ("regression", {}),
        ("flow", {"temperature": 0.5}),
    ],
)
def test_compiled_policy_gives_the_eager_twists_for_the_same_seed(objective, head, rollout):
    eager = rollout(_policy(objective, **head), 3)
    compiled = rollout(_policy(objective, **head).compile(3), 3)
    np.testing.assert_allclose(compiled, eager, rtol=1e-6, atol=1e-7)


def test_a_subset_replan_pads_to_the_compiled_batch_and_matches_eager(rollout):
    eager = rollout(_policy(), 3, reset_at=3)  # env 0 replans alone at step 3
    compiled = rollout(_policy().compile(3), 3, reset_at=3)
    np.testing.assert_allclose(compiled, eager, rtol=1e-6, atol=1e-7)


def test_a_compiled_policy_refuses_another_batch_size_dtype_or_sampling_plan():
    policy = _policy().compile(2)
    obs = ServoEnv(3, "A", seed=0).reset()
    with pytest.raises(ValueError, match="compiled for batch_size=2, got 3 envs"):
        policy.act(obs)
    obs2 = ServoEnv(2, "A", seed=0).reset()
    policy.decoder.sampling = {"steps": 2}
    with pytest.raises(ValueError, match="decoder.sampling changed since compile"):
        policy.act(obs2)
    policy.decoder.sampling = {}
    policy.double()
    with pytest.raises(ValueError, match="compiled for torch.float32, its weights are now"):
        policy.act(obs2)
    policy.compile(2)  # compiled again in float64: runs
    assert policy.act(obs2).shape == (2, 6)
    assert policy.compile(None).compiled is None  # back to the eager path
    policy.reset()  # another batch size starts new episodes
    assert policy.act(obs).shape == (3, 6)


def test_compile_refuses_a_sampler_with_per_step_noise_and_bad_arguments():
    with pytest.raises(ValueError, match="draws noise at every step"):
        _policy("ddpm", sampler="ddpm").compile(1)
    with pytest.raises(ValueError, match="unknown compile backend .tvm.; valid: jit, aoti"):
        _policy().compile(1, backend="tvm")
    with pytest.raises(ValueError, match="batch_size must be an int >= 1"):
        _policy().compile(0)


def test_compiling_keeps_the_state_dict_and_checkpoint_unchanged(tmp_path):
    policy = _policy()
    keys = set(policy.state_dict())
    policy.compile(1)
    assert set(policy.state_dict()) == keys
    policy.save(tmp_path / "p")
    assert set(ServoPolicy.load(tmp_path / "p").state_dict()) == keys


def test_aoti_without_a_cxx_compiler_warns_and_says_it_compiled_with_jit(monkeypatch):
    monkeypatch.setenv("CXX", "no-such-cxx-compiler")
    with pytest.warns(UserWarning, match=r"no C\+\+ compiler .* with the jit backend instead"):
        policy = _policy().compile(1, backend="aoti")
    assert policy.compiled.backend == "jit"
    assert policy.act(ServoEnv(1, "A", seed=0).reset()).shape == (1, 6)
