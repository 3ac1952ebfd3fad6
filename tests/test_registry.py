"""The extension registries: every registered encoder x decoder builds, acts and round-trips
bit-exactly; the trainers' choices come from the registries (the CLI's: test_cli.py); a backbone
module imports no adapter."""

import subprocess
import sys

import numpy as np
import pytest
import torch

from diffhead.adapters import DECODERS, ENCODERS, ServoPolicy
from diffhead.backbones.corners import CornerEncoder
from diffhead.cli import build_parser
from diffhead.registry import Decoder, Encoder, register_encoder
from diffhead.train import SequenceConfig, TrainConfig, build_policy

PAIRS = [(e, d) for e in ENCODERS.names() for d in DECODERS.names()]


@pytest.mark.parametrize(("encoder", "decoder"), PAIRS)
def test_every_registered_pair_builds_acts_and_round_trips_bit_exactly(
    encoder, decoder, tmp_path, rollout
):
    torch.manual_seed(0)
    enc = ENCODERS[encoder]()
    dec = DECODERS[decoder].for_features(enc.feature_dim)
    assert isinstance(enc, Encoder) and isinstance(dec, Decoder)
    policy = ServoPolicy(enc, dec, seed=3).eval()
    assert policy.config()["encoder"]["type"] == encoder
    assert policy.config()["decoder"]["type"] == decoder
    twists = rollout(policy, 3, steps=3, seed=7)
    assert twists.shape == (3, 3, 6) and np.isfinite(twists).all()
    # rollout() starts with policy.reset(), which replays the same draws
    np.testing.assert_array_equal(rollout(policy, 3, steps=3, seed=7), twists)

    policy.save(tmp_path / "policy")
    loaded = ServoPolicy.load(tmp_path / "policy")
    assert loaded.config() == policy.config()
    state, loaded_state = policy.state_dict(), loaded.state_dict()
    assert state.keys() == loaded_state.keys()
    for key, value in state.items():
        assert torch.equal(value, loaded_state[key]), key
    np.testing.assert_array_equal(rollout(loaded, 3, steps=3, seed=7), twists)


def test_an_unknown_type_names_the_registered_ones():
    with pytest.raises(ValueError, match="unknown encoder type 'nope'; registered: corners"):
        ENCODERS.build({"type": "nope"})
    with pytest.raises(ValueError, match="already registered"):
        register_encoder("corners")(type("Other", (), {}))


def test_the_trainers_offer_what_is_registered():
    assert ENCODERS.backbones("online") == ("corners",)
    assert ENCODERS.backbones("sequence") == ("graphvs", "graphdiffvs")
    assert DECODERS.names("online") == ("diffusion", "regression")
    with pytest.raises(ValueError, match="valid: corners"):
        TrainConfig(backbone="graphvs")
    with pytest.raises(ValueError, match="valid: graphvs, graphdiffvs"):
        SequenceConfig(backbone="corners")


def test_a_new_backbone_is_one_registered_class(monkeypatch):
    monkeypatch.setattr(ENCODERS, "_entries", dict(ENCODERS._entries))  # undone after the test

    @register_encoder("corners-toy", trainer="online")
    class ToyEncoder(CornerEncoder):
        def config(self) -> dict:
            return {**super().config(), "type": "corners-toy"}

    cfg = TrainConfig(backbone="corners-toy", width=16, depth=1, horizon=2)
    policy = build_policy(cfg)
    assert type(policy.encoder) is ToyEncoder
    assert type(ServoPolicy.from_config(policy.config()).encoder) is ToyEncoder
    args = build_parser().parse_args(["train", "--backbone", "corners-toy", "--out", "x"])
    assert args.backbone == "corners-toy"


def test_backbones_import_no_adapter_and_the_moved_glue_keeps_a_deprecated_alias():
    code = (
        "import sys, diffhead.backbones\n"
        "print(sorted(m for m in sys.modules if m.startswith('diffhead.adapters')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    from diffhead.adapters import graphdiffvs
    from diffhead.backbones import graphvs

    with pytest.warns(DeprecationWarning, match="moved to diffhead.adapters.graph.graphdiffvs"):
        assert graphvs.graphdiffvs is graphdiffvs
