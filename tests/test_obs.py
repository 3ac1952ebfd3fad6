"""ServoObs (`diffhead.obs`): array-likes become numpy arrays, and `validate` refuses a missing
or cast mask and values that are not (reasonable) numbers, naming the field."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffhead.adapters import ServoPolicy


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"valid": None}, "ServoObs.valid must be a .* bool array"),
        ({"valid": np.ones((2, 4))}, "ServoObs.valid must be a bool array, got dtype float64"),
        ({"current": np.full((2, 1, 4, 2), "a")}, "ServoObs.current must hold real numbers"),
        ({"desired": np.full((2, 4, 2), 1e20)}, "ServoObs.desired holds .* beyond 1e"),
        ({"current": np.full((2, 1, 4, 2), -(2**63))}, "ServoObs.current holds .* beyond 1e"),
        ({"current": np.full((2, 1, 4, 2), np.nan)}, "ServoObs.current contains NaN or inf"),
        ({"desired": np.full((2, 4, 2), -np.inf)}, "ServoObs.desired contains NaN or inf"),
        ({"pose": np.full((2, 4, 4), np.nan)}, "ServoObs.pose contains NaN or inf"),
    ],
)
def test_servo_obs_validate_refuses_a_missing_or_cast_mask_and_non_numbers(
    changes, match, blank_obs
):
    with pytest.raises(ValueError, match=match):
        blank_obs(2, **changes).validate()


def test_servo_obs_takes_torch_tensors_and_lists_as_arrays_and_refuses_ragged_input(blank_obs):
    ref = blank_obs(2, current=np.linspace(-0.1, 0.1, 16).reshape(2, 1, 4, 2))
    policy = ServoPolicy.load("diffusionvs")
    expected = policy.act(ref)
    for current in (torch.from_numpy(ref.current), ref.current.tolist()):
        obs = blank_obs(2, current=current)
        assert isinstance(obs.current, np.ndarray) and obs.validate().batch_size == 2
        policy.reset()
        np.testing.assert_array_equal(policy.act(obs), expected)
    with pytest.raises(TypeError, match="ServoObs.current must be an array"):
        blank_obs(2, current=[[[[0.0, 0.0]]], [[[0.0]]]])
