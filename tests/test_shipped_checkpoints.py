"""Every shipped checkpoint still acts exactly as it did when its twists were recorded.

`data/shipped_twists.json` (written by `data/record_shipped_twists.py`) holds fixed
observations (two control steps of three Set-A envs per board), the twists each shipped policy
returned for them, and head samples of the flow and DDPM heads for a fixed noise seed under
several samplers. A change to the heads, samplers, codec or policy that alters a shipped
policy's output by even one bit fails here.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from diffhead.adapters import ServoPolicy, shipped_checkpoints
from diffhead.obs import ServoObs

PINS = json.loads((Path(__file__).parent / "data" / "shipped_twists.json").read_text())


def _observations(key: str) -> list[ServoObs]:
    return [
        ServoObs(
            current=np.asarray(o["current"]),
            desired=np.asarray(o["desired"]),
            valid=np.asarray(o["valid"], dtype=bool),
            points_star=np.asarray(o["points_star"]),
            pose=np.asarray(o["pose"]),
        )
        for o in PINS["observations"][key]
    ]


def test_every_shipped_checkpoint_is_pinned():
    unpinned = sorted(set(shipped_checkpoints()) - set(PINS["twists"]))
    record = "python tests/data/record_shipped_twists.py --add " + " ".join(unpinned)
    assert not unpinned, f"pin the new shipped checkpoints: {record}"
    assert set(PINS["twists"]) <= set(shipped_checkpoints()), "a pinned checkpoint is gone"


@pytest.mark.parametrize("name", sorted(PINS["twists"]))
def test_shipped_policy_gives_the_recorded_twists_bit_for_bit(name):
    pin = PINS["twists"][name]
    policy = ServoPolicy.load(name)
    policy.reset()
    for obs, expected in zip(_observations(pin["observations"]), pin["twists"], strict=True):
        np.testing.assert_array_equal(policy.act(obs), np.asarray(expected))


@pytest.mark.parametrize("key", sorted(PINS["head_samples"]))
def test_shipped_head_samples_the_recorded_actions_bit_for_bit(key):
    name, sampler, steps = key.split("/")
    head = ServoPolicy.load(name).decoder.head
    cond = torch.linspace(-1, 1, 2 * head.cond_dim).view(2, head.cond_dim)
    got = head.sample(
        cond, steps=int(steps), generator=torch.Generator().manual_seed(3), sampler=sampler
    )
    np.testing.assert_array_equal(got.flatten().double().numpy(), PINS["head_samples"][key])
