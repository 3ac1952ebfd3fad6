"""GraphVS / GraphDiffVS as servo policies and their sequence trainer: checkpoints, the
recurrent memory inside ServoPolicy.act, GraphDiffVS learning, resume, and Table III."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from diffhead.adapters import (
    DiffusionDecoder,
    ServoPolicy,
    graphdiffvs,
    graphvs_policy,
    obs_to_tensors,
)
from diffhead.backbones.graphvs import GraphVS, GraphVSDecoder
from diffhead.bench.compare import compare, format_table
from diffhead.bench.paper import TABLE_III
from diffhead.control import PBVS, Expert, pbvs_pose
from diffhead.sim import BOARD_PRESETS, ServoEnv
from diffhead.train.sequence import (
    SequenceConfig,
    SequenceRun,
    SetBlocks,
    build_graph_net,
    build_graph_policy,
    teacher_twist,
)

BOARD = BOARD_PRESETS["grid2x2"].to_dict()


def _tiny(kind: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return GraphVS(hidden=16) if kind == "graphvs" else graphdiffvs(16, width=16, depth=1)


@pytest.mark.parametrize("kind", ["graphvs", "graphdiffvs"])
def test_graph_policy_save_load_round_trip(tmp_path, servo_obs, kind):
    policy = graphvs_policy(_tiny(kind), board=BOARD, seed=5)
    assert policy.n_act == 1 and policy.horizon == 1 and policy.board == BOARD
    policy.save(tmp_path / "p")
    loaded = ServoPolicy.load(tmp_path / "p")
    assert loaded.config() == policy.config()
    assert type(loaded.decoder) is type(policy.decoder)
    for k, v in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    obs = servo_obs(4, n_points=16, seed=3)
    policy.eval().reset()
    assert np.array_equal(loaded.act(obs), policy.act(obs))  # same weights, same seeded noise


def test_graph_decoder_config_rejects_another_type():
    with pytest.raises(ValueError, match="graphvs"):
        GraphVSDecoder.from_config({"type": "diffusion", "hidden": 16, "norm_weight": 0.1})


def test_act_with_a_missing_point_carries_and_resets_the_memory(servo_obs):
    policy = graphvs_policy(_tiny("graphvs"), board=BOARD).eval()
    obs = servo_obs(4, n_points=16, seed=3)
    obs.valid[0, 3] = False  # one corner of env 0 not seen
    obs.current[0, :, 3] = 0.0
    obs.valid[1] = False  # env 1 sees nothing: it cannot act
    first = policy.act(obs)
    assert first.shape == (4, 6) and np.isfinite(first).all()
    assert np.all(first[1] == 0) and np.abs(first[0]).sum() > 0
    second = policy.act(obs)  # the same frame again: the GRU memory changed the twist
    assert not np.allclose(second[[0, 2, 3]], first[[0, 2, 3]])
    policy.reset(mask=np.array([True, False, False, False]))
    third = policy.act(obs)
    np.testing.assert_allclose(third[0], first[0], rtol=1e-5, atol=1e-7)  # memory zeroed
    assert not np.allclose(third[2:], first[2:])


def test_a_few_graphdiffvs_steps_lower_its_loss_on_the_teacher(servo_obs):
    net = _tiny("graphdiffvs")
    assert isinstance(net.decoder, DiffusionDecoder)
    obs = servo_obs(32, n_points=16, seed=4)
    x = obs_to_tensors(obs)
    target = torch.as_tensor(pbvs_pose(obs.pose, 1.0)).float() / net.encoder.twist_scale(x)

    def fixed_loss() -> float:  # the same flow times and noise before and after
        torch.manual_seed(7)
        with torch.no_grad():
            return float(net.decoder.loss(net.encoder(x)[0], target))

    start = fixed_loss()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(120):
        loss = net.decoder.loss(net.encoder(x)[0], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert fixed_loss() < 0.7 * start


def test_graphdiffvs_samples_deterministically_in_two_steps_by_default():
    net = graphdiffvs(16, width=16, depth=1)
    cfg = net.decoder.head.config
    assert (cfg.steps, cfg.temperature) == (2, 0.0)
    other = graphdiffvs(16, width=16, depth=1, steps=4, temperature=1.0).decoder.head.config
    assert (other.steps, other.temperature) == (4, 1.0)
    feature = torch.randn(5, 16)
    with torch.no_grad():
        assert torch.equal(net.decoder(feature), net.decoder(feature))


def _cfg(**kw) -> SequenceConfig:
    base = dict(
        backbone="graphdiffvs",
        frames=24,
        sampling=("A",),
        num_envs=3,
        tbptt=2,
        hidden=16,
        width=16,
        depth=1,
        warmup=1,
        eval_every=12,
        eval_trials=2,
        log_every=6,
        checkpoint_every=6,
    )
    return SequenceConfig(**{**base, **kw})


def test_sequence_trainer_resumes_a_killed_run(tmp_path, monkeypatch):
    cfg = _cfg()
    assert cfg.frames_per_update == 6 and cfg.total_updates == 4

    def killed(self):
        raise KeyboardInterrupt  # dies at the first validation, after the 6-frame checkpoint

    monkeypatch.setattr(SequenceRun, "validate", killed)
    with pytest.raises(KeyboardInterrupt):
        SequenceRun(cfg, tmp_path, progress=False).train()
    monkeypatch.undo()
    run = SequenceRun(cfg, tmp_path, progress=False)
    assert run.frames == 6 and run.learner.updates == 1  # picked up the checkpoint
    saved = {k: v.clone() for k, v in run.learner.policy.state_dict().items()}
    policy = run.train()
    assert run.frames == 24 and run.learner.updates == 4
    assert any(not torch.equal(saved[k], v) for k, v in run.learner.policy.state_dict().items())
    log = json.loads((tmp_path / "log.json").read_text())
    assert [r["frames"] for r in log["rows"]] == [6, 12, 18, 24]
    assert "val_sr_A" in log["rows"][-1]
    assert "val_sr_A" in log["rows"][-1] and log["rows"][-1]["frames_per_s"] > 0
    assert ServoPolicy.load(tmp_path / "policy").config() == policy.config()
    with pytest.raises(ValueError, match="another config"):
        SequenceRun(_cfg(seed=2), tmp_path, progress=False)


def test_the_sequence_draw_is_one_env_per_set_block_with_its_own_generator():
    """SetBlocks gives one ServoEnv the episodes that a ServoEnv per set (seed + 7919 k, set
    by set) would start: the draw of every sequence run so far, restarts included."""
    sets, per_set, seed = ("A", "B", "C"), 2, 11
    env = ServoEnv(3 * per_set, sets, board="grid2x2", seed=seed)
    draw = SetBlocks(sets, env, seed)
    parts = [
        ServoEnv(per_set, s, board="grid2x2", seed=seed + 7919 * k) for k, s in enumerate(sets)
    ]
    env.reset(episodes=draw())
    for part in parts:
        part.reset()
    mask = np.array([True, False, False, False, True, True])
    env.reset(mask=mask, episodes=draw(mask))
    for k, part in enumerate(parts):
        block = mask[k * per_set : (k + 1) * per_set]
        if block.any():
            part.reset(mask=block)
    for got, field in ((env.T_wc, "T_wc"), (env.T_wd, "T_wd")):
        want = np.concatenate([getattr(p, field) for p in parts])
        np.testing.assert_array_equal(got, want)


def test_a_budget_that_does_not_divide_ends_with_a_validated_row(tmp_path):
    cfg = _cfg(frames=20)  # 6 frames per update: the last update ends at 18 frames
    assert cfg.total_updates == 3
    SequenceRun(cfg, tmp_path, progress=False).train()
    last = json.loads((tmp_path / "log.json").read_text())["rows"][-1]
    assert last["frames"] == 18 and "val_sr_A" in last


def test_cns_inits_share_the_encoder_and_differ_only_in_the_decoder(cns_weights):
    cns = GraphVS.from_cns_state_dict(cns_weights).state_dict()

    def net(backbone: str, init: str) -> dict:
        cfg = SequenceConfig(backbone=backbone, init=init, init_weights=str(cns_weights))
        return build_graph_net(cfg).state_dict()

    for backbone in ("graphvs", "graphdiffvs"):
        for init in ("cns-encoder", "cns"):
            got = net(backbone, init)
            assert all(torch.equal(got[k], v) for k, v in cns.items() if k.startswith("encoder."))
    fresh, kept = net("graphvs", "cns-encoder"), net("graphvs", "cns")
    decoder = [k for k in cns if k.startswith("decoder.")]
    assert all(torch.equal(kept[k], cns[k]) for k in decoder)
    assert not any(torch.equal(fresh[k], cns[k]) for k in decoder)  # a fresh, seeded decoder
    assert all(torch.equal(fresh[k], v) for k, v in net("graphvs", "cns-encoder").items())


def test_teachers_are_the_pbvs_and_hybrid_laws_on_the_true_state(servo_obs):
    obs = servo_obs(8, n_points=16, seed=3)
    np.testing.assert_array_equal(teacher_twist(obs, "pbvs", 1.0), pbvs_pose(obs.pose, 1.0))
    np.testing.assert_array_equal(teacher_twist(obs, "hybrid", 1.0), Expert(gain=1.0).act(obs))
    with pytest.raises(ValueError, match="valid: pbvs, hybrid"):
        teacher_twist(obs, "ibvs", 1.0)
    with pytest.raises(ValueError, match="valid: pbvs, hybrid"):
        SequenceConfig(teacher="ibvs")


def test_sequence_config_names_the_valid_choices():
    with pytest.raises(ValueError, match="graphvs, graphdiffvs"):
        SequenceConfig(backbone="corners")
    for init in ("cns", "cns-encoder"):
        with pytest.raises(ValueError, match="init_weights"):
            SequenceConfig(init=init)
    with pytest.raises(ValueError, match="scratch, cns-encoder, cns, checkpoint"):
        SequenceConfig(init="pretrained")
    with pytest.raises(ValueError, match="split evenly"):
        SequenceConfig(num_envs=4, sampling=("A", "B", "C"))


def test_compare_prints_table3_beside_the_paper():
    result = compare({"graphvs": PBVS(), "graphdiffvs": Expert()}, ["A"], trials=3, progress=False)
    assert [(r["method"], r["set"]) for r in result["rows"]] == [
        ("graphvs", "A"),
        ("graphdiffvs", "A"),
    ]
    assert result["rows"][0]["paper"] == TABLE_III["graphvs"]["A"]
    assert result["rows"][0]["smoothness"] >= 0
    for row in result["rows"]:  # every miss has its cause
        failures = row["failures"]
        assert sum(failures["causes"].values()) == failures["failures"]
        assert failures["failures"] == round(3 * (1 - row["sr"] / 100))
    result["rows"][1].update(sr=0.0, te_cm=None, re_deg=None)  # a method with no success
    text = format_table(result)
    lines = text.splitlines()
    assert "3 trials" in lines[0] and "SR %" in lines[1]
    assert lines[3].split()[:4] == ["A", "graphvs", f"{result['rows'][0]['sr']:.0f}", "98"]
    assert lines[4].split() == ["A", "graphdiffvs", "0", "100", "-", "0.19", "-", "0.14"]


def test_checkpoint_init_fine_tunes_a_trained_policy_of_the_same_backbone(tmp_path):
    trained = graphvs_policy(_tiny("graphvs"), board=BOARD, seed=5)
    trained.save(tmp_path / "trained")
    cfg = _cfg(backbone="graphvs", init="checkpoint", init_weights=str(tmp_path / "trained"))
    start = build_graph_policy(cfg)
    for k, v in trained.state_dict().items():
        assert torch.equal(start.state_dict()[k], v), k
    with pytest.raises(ValueError, match="does not match the architecture"):
        build_graph_policy(cfg.replace(backbone="graphdiffvs"))
    with pytest.raises(ValueError, match="checkpoint's path or shipped name"):
        SequenceConfig(init="checkpoint")


def test_a_run_trains_and_validates_on_its_observation(tmp_path):
    with pytest.raises(ValueError, match="observation"):
        _cfg(observation="blurry")
    logs = {}
    for name in ("exact", "gaussian:5"):
        policy = SequenceRun(_cfg(observation=name), tmp_path / name, progress=False).train()
        assert policy.meta["observation"]["name"] == name
        logs[name] = json.loads((tmp_path / name / "log.json").read_text())
    assert logs["gaussian:5"]["config"]["observation"] == "gaussian:5"
    # same seeds, same episodes: only what the net saw differs, so its losses do
    losses = {n: [r["loss"] for r in log["rows"]] for n, log in logs.items()}
    assert losses["exact"] != losses["gaussian:5"]


def test_a_mip_graphdiffvs_trains_saves_and_acts(tmp_path, servo_obs):
    with pytest.raises(ValueError, match="applies to graphdiffvs only"):
        SequenceConfig(backbone="graphvs", objective="mip")
    with pytest.raises(ValueError, match="valid: flow, ddpm, shortcut, mip"):
        SequenceConfig(backbone="graphdiffvs", objective="euler")
    policy = SequenceRun(_cfg(objective="mip"), tmp_path, progress=False).train()
    assert policy.decoder.head.config.objective == "mip"
    loaded = ServoPolicy.load(tmp_path / "policy")
    assert loaded.decoder.head.config.objective == "mip"
    obs = servo_obs(2, n_points=16, seed=3)
    policy.eval().reset(), loaded.eval().reset()
    np.testing.assert_allclose(loaded.act(obs), policy.act(obs), atol=1e-6)
