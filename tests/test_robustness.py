"""Nothing silently wrong in the heads (issue 12, item 12): a huge condition stays in the
documented clip, and a loss on an empty batch is refused, not nan. The rest of issue 12's
refusals moved beside what they test: bad configs, diverged training and run folders to
test_train.py, CLI input to test_cli.py, and the ServoObs, ServoPolicy, codec and camera items
to test_obs.py, test_policy.py, test_codec.py and test_camera.py."""

from __future__ import annotations

import pytest
import torch

from diffhead.adapters import ServoPolicy

# ---------------------------------------------------------------- heads (item 12)


@pytest.mark.parametrize("objective", ["flow", "ddpm", "regression"])
def test_head_sample_with_a_huge_condition_stays_in_the_documented_clip(objective):
    from diffhead.heads import DiffusionHead, RegressionHead

    torch.manual_seed(0)
    if objective == "regression":
        head = RegressionHead(16, 8, 4, width=32, depth=2)
    else:
        head = DiffusionHead(16, 8, 4, width=32, depth=2, objective=objective)
    out = head.sample(torch.full((2, 16), 3e38))
    assert not out.isnan().any() and out.abs().max() <= 1.0


def test_a_loss_on_an_empty_batch_is_refused_not_nan(blank_obs):
    from diffhead.adapters.policy import obs_to_tensors
    from diffhead.heads import DiffusionHead, RegressionHead

    for head in (DiffusionHead(16, 8, 4, width=16, depth=1), RegressionHead(16, 8, 4, width=16)):
        with pytest.raises(ValueError, match="empty batch"):
            head.loss(torch.zeros(0, 16), torch.zeros(0, 4, 8))
    policy = ServoPolicy.load("regression")
    two = obs_to_tensors(blank_obs(2))
    batch = {k: torch.zeros((0, *v.shape[1:])) for k, v in two.items()}
    batch["valid"] = batch["valid"].bool()
    batch["expert"] = torch.zeros(0, policy.horizon, 6)
    with pytest.raises(ValueError, match="empty batch"):
        policy.loss(batch)
