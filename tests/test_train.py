"""Training: the replay buffer, the collector's labels, the learner, configs and presets (bad
values refused naming the field), divergence reported before it reaches the weights, online /
static runs that improve the policy, log, and resume after a kill, and run folders (locked,
checkpoints checked)."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from pinning import FLOAT64, WEIGHTS_RTOL, FloatDtypes, Tolerance, exact_mismatch, mismatch

from diffhead.adapters import ServoPolicy
from diffhead.bench import evaluate
from diffhead.control import PnPPBVS
from diffhead.sim import Rollout, ServoEnv
from diffhead.sim.rollout import SUCCESS_RE, SUCCESS_TE
from diffhead.train import (
    Collector,
    Learner,
    ReplayBuffer,
    Run,
    TrainConfig,
    build_policy,
    transition_specs,
)
from diffhead.train.collect import observed_expert_chunk
from diffhead.train.presets import NOT_SHIPPED, PRESETS, preset
from diffhead.train.runlog import RunFolder, RunFolderLocked
from diffhead.train.sequence import SequenceConfig

CHECKPOINTS = Path(__file__).resolve().parents[1] / "diffhead" / "checkpoints"

SPECS = {"id": ((), "int64"), "x": ((2, 3), "float32")}


def _items(ids) -> dict[str, np.ndarray]:
    """Transitions tagged 1, 2, ... (an unfilled slot reads id 0)."""
    ids = np.asarray(ids, dtype=np.int64)
    return {"id": ids, "x": np.broadcast_to(ids[:, None, None], (len(ids), 2, 3)).astype("f4")}


def _held(buf: ReplayBuffer) -> list[int]:
    return sorted(buf.gather(np.arange(len(buf)))["id"].tolist())


def _sampled(buf: ReplayBuffer, n: int = 2000) -> set[int]:
    batch = buf.sample(n)
    assert torch.equal(batch["x"][:, 0, 0].long(), batch["id"])  # rows stay aligned
    return set(batch["id"].tolist())


# ---------------------------------------------------------------- ReplayBuffer


def test_buffer_partly_filled_samples_only_filled_slots():
    buf = ReplayBuffer(10, SPECS, seed=0)
    with pytest.raises(RuntimeError, match="empty"):
        buf.sample(4)
    buf.add(_items([1, 2, 3]))
    assert len(buf) == 3 and buf.added == 3
    assert _sampled(buf) == {1, 2, 3}  # never an unfilled (id 0) slot, every filled one
    batch = buf.sample(5)
    assert batch["x"].dtype == torch.float32 and batch["x"].shape == (5, 2, 3)
    with pytest.raises(IndexError, match=r"\[0, 3\)"):
        buf.gather(np.array([3]))


def test_buffer_wraps_around_and_keeps_the_newest():
    buf = ReplayBuffer(5, SPECS, seed=0)
    buf.add(_items([1, 2, 3]))
    buf.add(_items([4, 5, 6, 7]))  # wraps: 1 and 2 are overwritten
    assert len(buf) == 5 and buf.added == 7
    assert _held(buf) == [3, 4, 5, 6, 7] and _sampled(buf) == {3, 4, 5, 6, 7}
    buf.add(_items([8]))  # overwrites the oldest (3)
    assert _held(buf) == [4, 5, 6, 7, 8]


def test_buffer_add_beyond_capacity_keeps_the_newest():
    buf = ReplayBuffer(4, SPECS, seed=0)
    buf.add(_items(range(1, 11)))  # one batch 2.5x the capacity, from an empty buffer
    assert len(buf) == 4 and _held(buf) == [7, 8, 9, 10] and _sampled(buf) == {7, 8, 9, 10}
    buf.add(_items([11]))
    assert _held(buf) == [8, 9, 10, 11]  # 7 was the oldest
    buf = ReplayBuffer(4, SPECS, seed=0)
    buf.add(_items([1, 2, 3]))
    buf.add(_items(range(4, 10)))  # beyond capacity from a cursor in the middle
    assert _held(buf) == [6, 7, 8, 9] and _sampled(buf) == {6, 7, 8, 9}
    buf.add(_items([10, 11]))
    assert _held(buf) == [8, 9, 10, 11]


def test_buffer_add_checks_names_and_shapes():
    buf = ReplayBuffer(4, SPECS)
    with pytest.raises(KeyError, match="missing \\['x'\\]"):
        buf.add({"id": np.zeros(2, dtype=np.int64)})
    with pytest.raises(ValueError, match=r"x must be \(n, 2, 3\)"):
        buf.add({"id": np.zeros(2, dtype=np.int64), "x": np.zeros((2, 3, 2))})
    with pytest.raises(ValueError, match=r"\(n, 2, 3\)"):
        buf.add({"id": np.zeros(2, dtype=np.int64), "x": np.zeros((3, 2, 3))})
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0, SPECS)


def test_buffer_save_load_gives_the_same_next_batches(tmp_path):
    buf = ReplayBuffer(6, SPECS, seed=3)
    buf.add(_items(range(1, 9)))
    buf.sample(7)  # move the generator
    buf.save(tmp_path / "b.npz")
    other = ReplayBuffer(6, SPECS, seed=99)
    other.load(tmp_path / "b.npz")
    assert (other.size, other.cursor, other.added) == (buf.size, buf.cursor, buf.added)
    for _ in range(3):
        a, b = buf.sample(16), other.sample(16)
        assert all(torch.equal(a[k], b[k]) for k in SPECS)
    buf.add(_items([20]))
    other.add(_items([20]))
    assert _held(other) == _held(buf) == [4, 5, 6, 7, 8, 20]
    with pytest.raises(ValueError, match="different buffer"):
        ReplayBuffer(7, SPECS).load(tmp_path / "b.npz")


# ---------------------------------------------------------------- Collector and Learner


def test_collector_labels_every_frame_with_the_expert_chunk():
    horizon, b = 3, 4
    collector = Collector(ServoEnv(b, "A"), None, horizon=horizon, seed=5)
    twin = ServoEnv(b, "A")
    obs = twin.reset(seed=5)
    frames = collector.collect(steps=3)
    specs = transition_specs(1, 4, horizon)
    assert set(frames) == set(specs)
    for k, (shape, _) in specs.items():
        assert frames[k].shape == (3 * b, *shape), k
    for t in range(3):  # the expert drives: the twin env replays it from its labels
        rows = slice(t * b, (t + 1) * b)
        chunk = twin.expert_chunk(horizon)
        np.testing.assert_array_equal(frames["expert"][rows], chunk)
        np.testing.assert_array_equal(frames["current"][rows], obs.current)
        obs, _ = twin.step(chunk[:, 0])
    buf = ReplayBuffer(64, specs)
    buf.add(frames)
    assert len(buf) == 3 * b


def test_the_observed_teacher_labels_states_near_the_goal_as_pnp_hybrid_acts():
    """Within the radius (true TE) a label is the expert law rolled from the PnP estimate of the
    observed views, whose first twist is `pnp-hybrid`'s; outside it, the true expert chunk."""
    horizon, b, radius = 4, 48, 0.03
    env = ServoEnv(b, "A", observation="detector")
    collector = Collector(env, None, horizon=horizon, seed=2, observed_teacher_radius=radius)
    hybrid, near_seen = PnPPBVS(law="hybrid"), 0
    for _ in range(40):  # the expert drives; expert_chunk() reads the envs without moving them
        obs, near, true = collector.obs, env.info()["te"] < radius, env.expert_chunk(horizon)
        label = collector.collect(1)["expert"]
        np.testing.assert_array_equal(label[~near], true[~near])
        if near.any():
            np.testing.assert_allclose(label[near, 0], hybrid.act(obs)[near], atol=1e-12)
            assert not np.allclose(label[near], true[near])  # a noisy view moves the labels
        near_seen += near.sum()
    assert near_seen > 100
    with pytest.raises(ValueError, match="observed_teacher_radius must be metres >= 0"):
        Collector(ServoEnv(2, "A"), None, observed_teacher_radius=-1.0)


def test_a_residual_student_learns_the_expert_chunk_minus_its_law_and_the_expert_drives_itself():
    """A residual policy's labels are the expert's chunk minus its law's chunk rolled from the
    same observed views; an expert-driven env moves by the expert's own twist, as a twin world
    stepped by that twist shows."""
    horizon, b = 3, 6
    cfg = TrainConfig(width=32, depth=1, horizon=horizon, frames=10, warmup_frames=0)
    policy = build_policy(cfg.replace(residual="pnp-hybrid"))
    env, twin = ServoEnv(b, "B", observation="detector"), ServoEnv(b, "B", observation="detector")
    collector = Collector(env, policy, horizon=horizon, expert_fraction=1.0, seed=3)
    twin.reset(seed=3)
    base = policy.residual_base
    for _ in range(3):
        obs, true = collector.obs, env.expert_chunk(horizon)
        law, solved = observed_expert_chunk(
            obs, np.arange(b), base.expert, base.corners, horizon, env.dt
        )
        assert solved.all()
        np.testing.assert_allclose(law[:, 0], PnPPBVS(law="hybrid").act(obs), atol=1e-12)
        np.testing.assert_allclose(collector.collect(1)["expert"], true - law, atol=1e-12)
        twin.step(true[:, 0])
        np.testing.assert_allclose(env.T_wc, twin.T_wc, atol=1e-12)


def test_the_observed_chunk_of_exact_corners_is_the_true_expert_chunk():
    """On exact corners PnP recovers the true points, so the rolled estimate (camera moved by
    exp(xi dt)^-1 in its own frame) reproduces the env's roll of the true state."""
    env = ServoEnv(16, ("A", "B", "C"))
    obs = env.reset(seed=4)
    rows = np.arange(16)
    chunk, solved = observed_expert_chunk(
        obs, rows, env.expert_policy, env.board.corners, 5, env.dt
    )
    assert solved.all()
    np.testing.assert_allclose(chunk, env.expert_chunk(5), atol=1e-7)


def test_collector_draws_expert_driven_episodes_at_the_given_fraction():
    policy = build_policy(TrainConfig(width=32, depth=1, horizon=2, frames=10, warmup_frames=0))
    collector = Collector(ServoEnv(2000, "A"), policy, horizon=2, expert_fraction=0.3, seed=0)
    assert abs(collector.by_expert.mean() - 0.3) < 0.04
    assert Collector(ServoEnv(8, "A"), None).expert_fraction == 1.0  # no student: all expert
    with pytest.raises(ValueError, match=r"expert_fraction must be in \[0, 1\]"):
        Collector(ServoEnv(2, "A"), policy, expert_fraction=1.5)


def test_episodes_restart_what_ended_and_redraw_only_those_drivers():
    env = ServoEnv(64, "A", seed=2, max_steps=5)
    env.reset()
    episodes = Rollout(env, 0.5, np.random.default_rng(0))
    first = episodes.by_expert.copy()
    assert 0 < first.sum() < 64
    twin = np.random.default_rng(0)
    np.testing.assert_array_equal(first, twin.random(64) < 0.5)  # one uniform per env
    for step in range(1, 6):
        before = episodes.by_expert.copy()
        obs, info, restart = episodes.step(env.expert())
        ended = info["done"] | ((info["te"] < SUCCESS_TE) & (info["re"] < SUCCESS_RE))
        np.testing.assert_array_equal(restart, ended)
        assert restart.all() == (step == 5)  # the 5-step timeout ends every episode
        np.testing.assert_array_equal(episodes.by_expert[~restart], before[~restart])
        assert (env.steps[restart] == 0).all() and (env.steps[~restart] == step).all()
    assert episodes.episodes == 64 and episodes.successes == 0 and episodes.feature_losses == 0
    np.testing.assert_array_equal(episodes.by_expert, twin.random(64) < 0.5)  # redrawn
    np.testing.assert_array_equal(
        episodes.drive(np.ones((64, 6)), np.zeros((64, 6)))[:, 0], episodes.by_expert
    )
    with pytest.raises(ValueError, match=r"expert_fraction must be in \[0, 1\]"):
        Rollout(env, 1.5, np.random.default_rng(0))


def test_learner_schedule_and_ema():
    torch.manual_seed(0)
    net = torch.nn.Linear(3, 1)

    class Quadratic(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net

        def loss(self, batch):
            return (self.net(batch["x"]) ** 2).mean()

    learner = Learner(Quadratic(), lr=1e-2, warmup=10, total_updates=110, ema_decay=0.5)
    assert learner.lr_at(0) == pytest.approx(1e-3) and learner.lr_at(9) == pytest.approx(1e-2)
    assert learner.lr_at(10) == pytest.approx(1e-2)
    assert learner.lr_at(60) == pytest.approx(1e-2 * (0.1 + 0.9 * 0.5))
    assert learner.lr_at(110) == learner.lr_at(500) == pytest.approx(1e-3)
    ema_before = {k: v.clone() for k, v in learner.ema.state_dict().items()}
    batch = {"x": torch.randn(8, 3)}
    losses = [learner.update(batch) for _ in range(30)]
    assert learner.updates == 30 and losses[-1] < losses[0]
    assert learner.weights().keys() == learner.policy.state_dict().keys()
    for k, v in learner.weights().items():  # the EMA lags behind the trained weights
        live = learner.policy.state_dict()[k]
        assert not torch.equal(v, live) and not torch.equal(v, ema_before[k])
    assert learner.published() is learner.ema


class _NanPolicy(torch.nn.Module):
    """A policy whose loss is nan."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(1))

    def loss(self, batch) -> torch.Tensor:
        return self.w.sum() * math.nan


def test_a_diverged_loss_is_reported_as_divergence_before_it_reaches_the_weights():
    learner = Learner(_NanPolicy(), ema_decay=None)
    with pytest.raises(FloatingPointError, match="training diverged: the loss is nan"):
        learner.update({})
    assert learner.updates == 0 and torch.equal(learner.policy.w.detach(), torch.ones(1))


def test_a_collector_given_diverged_weights_says_so():
    policy = build_policy(TrainConfig(width=16, depth=1, horizon=2))
    collector = Collector(ServoEnv(2, "A"), policy, horizon=2)
    weights = {k: v.clone() for k, v in policy.state_dict().items()}
    name = next(k for k, v in weights.items() if v.is_floating_point())
    weights[name].view(-1)[0] = math.nan
    with pytest.raises(FloatingPointError, match=f"training diverged: .*{name}"):
        collector.load_weights(weights)


# ---------------------------------------------------------------- TrainConfig and presets


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"head": "mlp"}, "unknown head 'mlp'; valid: diffusion, regression"),
        ({"objective": "score"}, "unknown objective 'score'; valid: flow, ddpm"),
        ({"backbone": "resnet"}, "unknown backbone 'resnet'; valid: corners"),
        ({"frames": 0}, "frames must be an int >= 1"),
        ({"num_envs": 2.5}, "num_envs must be an int, got 2.5"),
        ({"horizon": 4, "n_act": 5}, r"n_act must be in \[1, horizon=4\]"),
        ({"expert_fraction": -0.1}, r"expert_fraction must be in \[0, 1\]"),
        ({"lr": 0.0}, "lr must be > 0"),
        ({"frames": 100, "warmup_frames": 100}, r"warmup_frames must be in \[0, frames\)"),
        ({"estimate_pose": True}, "estimate_pose applies to with_pose runs only"),
        ({"with_pose_error": True}, "with_pose_error applies to with_pose runs only"),
        ({"rotation_error": "cos"}, "unknown rotation_error 'cos'; valid: angle, sin"),
        ({"hard_turns": 1.0}, r"hard_turns must be a probability in \[0, 1\)"),
        ({"observed_teacher_radius": -0.01}, "observed_teacher_radius must be metres >= 0"),
        ({"observed_teacher_radius": math.nan}, "observed_teacher_radius must be"),
        ({"residual": "ibvs-mean"}, "unknown residual 'ibvs-mean'; valid: None, pnp-pbvs"),
        ({"residual": "pnp-hybrid", "static": True}, "residual applies to online runs only"),
    ],
)
def test_train_config_errors_name_the_valid_choices(changes, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**changes)


@pytest.mark.parametrize("config", [TrainConfig, SequenceConfig])
@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"frames": 0}, "frames must be an int >= 1, got 0"),
        ({"eval_trials": True}, "eval_trials must be an int, got True"),
        ({"checkpoint_every": -5}, "checkpoint_every must be an int >= 1"),
        ({"eval_seed": -1}, "eval_seed must be >= 0"),
        ({"lr": -1e-3}, "lr must be > 0"),
        ({"expert_fraction": 2.0}, r"expert_fraction must be in \[0, 1\]"),
        ({"steps": 0}, "steps must be None or an int >= 1"),
        ({"ema_decay": 1.5}, r"ema_decay must be in \[0, 1\) or None"),
    ],
)
def test_every_training_config_checks_the_shared_fields_alike(config, changes, match):
    with pytest.raises(ValueError, match=match):
        config(**changes)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"lr": math.nan}, "lr must be a finite number, got nan"),
        ({"lr": math.inf}, "lr must be a finite number"),
        ({"weight_decay": -1e-3}, "weight_decay must be >= 0"),
        ({"steps": 0}, "steps must be None or an int >= 1"),
        ({"depth": -1}, "depth must be >= 0"),
        ({"warmup_frames": 100.5}, "warmup_frames must be an int, got 100.5"),
        ({"frames": 1e6}, "frames must be an int, got 1000000.0"),
        ({"with_pose": 1}, "with_pose must be a bool"),
        ({"seed": -1}, "seed must be >= 0"),
        ({"ema_decay": math.nan}, "ema_decay must be a finite number"),
    ],
)
def test_train_config_refuses_non_finite_negative_and_fractional_values(changes, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**changes)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"lr": math.nan}, "lr must be a finite number"),
        ({"weight_decay": -1.0}, "weight_decay must be >= 0"),
        ({"steps": 0}, "steps must be None or an int >= 1"),
        ({"depth": -1}, "depth must be >= 0"),
        ({"warmup": 2.5}, "warmup must be an int"),
        ({"grad_clip": 0.0}, "grad_clip must be > 0"),
        ({"gain": math.inf}, "gain must be a finite number"),
        ({"ema_decay": 1.0}, r"ema_decay must be in \[0, 1\)"),
        ({"sampling": "AB"}, "sampling must be a tuple of str"),
    ],
)
def test_sequence_config_refuses_non_finite_negative_and_fractional_values(changes, match):
    with pytest.raises(ValueError, match=match):
        SequenceConfig(**changes)


def test_train_config_rejects_an_unknown_sampling_set():
    with pytest.raises(ValueError, match="A, B, C"):
        TrainConfig(sampling="D")


def test_train_config_round_trips_and_presets_cover_the_shipped_names():
    cfg = TrainConfig(frames=1000, warmup_frames=10, with_pose=True, ema_decay=None)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown TrainConfig keys"):
        TrainConfig.from_dict({**cfg.to_dict(), "epochz": 3})
    assert cfg.total_updates == (1000 - 10) // cfg.frames_per_update
    assert TrainConfig(static=True, frames=512, epochs=3, batch_size=64).total_updates == 24
    # the graph checkpoints come from the sequence trainer (benchmarks/, not TrainConfig presets)
    shipped = {p.stem for p in CHECKPOINTS.glob("*.json") if not p.stem.startswith("graph")}
    assert set(PRESETS) - set(NOT_SHIPPED) == shipped  # each made a shipped checkpoint, and back
    assert set(NOT_SHIPPED) <= set(PRESETS)
    assert preset("diffusionvs-ddpm").objective == "ddpm"
    assert preset("regression-pose").head == "regression" and preset("regression-pose").with_pose

    def budget(p):
        stage1 = budget(preset(p.init)) if p.init else ()
        return (
            p.frames,
            p.num_envs,
            p.width,
            p.depth,
            p.total_updates,
            p.observation,
            p.sampling,
            p.n_act,
        ) + stage1

    for name, cfg in PRESETS.items():  # the pairs of Table I: equal budget, other head
        if cfg.head == "diffusion" and cfg.objective == "flow":
            twin = name.replace("diffusionvs", "regression")
            assert preset(twin).head == "regression" and budget(preset(twin)) == budget(cfg)
    with pytest.raises(ValueError, match="unknown preset 'dvs'; valid: diffusionvs"):
        preset("dvs")


# ---------------------------------------------------------------- runs

_DATA = Path(__file__).resolve().parent / "data"
_spec = importlib.util.spec_from_file_location(
    "record_train_reference", _DATA / "record_train_reference.py"
)
reference = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(reference)
TRAIN_PINS = json.loads((_DATA / "train_reference.json").read_text())


def test_every_reference_run_is_pinned():
    assert set(TRAIN_PINS) == set(reference.REFERENCE_RUNS)


def train_mismatch(got: dict, pin: dict) -> list[str]:
    """What differs between a reference run's fingerprint `got` and its pin (empty: none).

    DESIGN section 9: training pins keep integers exact and floats within tolerance. The
    counters (frames, updates, the rows' integer fields) must be equal; the rows' floats
    (losses, lr, SRs, TEs) within `pinning.FLOAT64`; each weight tensor's shape and dtype
    equal and its summary numbers (norm, projections) within `WEIGHTS_RTOL` of its norm (the
    float64 runs differ by at most 4.2e-11 of a norm between kernel paths)."""
    found = [
        exact_mismatch("frames", got["frames"], pin["frames"]),
        exact_mismatch("updates", got["updates"], pin["updates"]),
        exact_mismatch(
            "rows' frames", [r["frames"] for r in got["rows"]], [r["frames"] for r in pin["rows"]]
        ),
    ]
    for i, (row, want) in enumerate(zip(got["rows"], pin["rows"], strict=False)):
        found.append(exact_mismatch(f"rows[{i}] fields", sorted(row), sorted(want)))
        for key in sorted(set(row) & set(want)):
            a, b = row[key], want[key]
            if isinstance(b, float) and isinstance(a, (int, float)) and not isinstance(a, bool):
                found.append(mismatch(f"rows[{i}].{key}", a, b, FLOAT64))
            else:
                found.append(exact_mismatch(f"rows[{i}].{key}", a, b))
    weights, pinned = got["weights"], pin["weights"]
    found.append(exact_mismatch("weight names", sorted(weights), sorted(pinned)))
    for name in sorted(set(weights) & set(pinned)):
        a, b = weights[name], pinned[name]
        found.append(exact_mismatch(f"weights {name} shape", a["shape"], b["shape"]))
        found.append(exact_mismatch(f"weights {name} dtype", a["dtype"], b["dtype"]))
        if "norm" not in b:
            found.append(exact_mismatch(f"weights {name}", a.get("values"), b["values"]))
            continue
        within = Tolerance(rtol=0.0, atol=WEIGHTS_RTOL * b["norm"])
        summary = [a["norm"], *a["projections"]] if "norm" in a else []
        found.append(mismatch(f"weights {name}", summary, [b["norm"], *b["projections"]], within))
    return [f for f in found if f is not None]


@pytest.mark.pin
@pytest.mark.parametrize("name", sorted(reference.REFERENCE_RUNS))
def test_a_tiny_float64_run_trains_the_pinned_counters_log_and_weights(tmp_path, name):
    """The online, static and sequence trainers give, for a fixed config and seed, trained in
    float64, the counters, log rows and weights pinned in data/train_reference.json (written
    by data/record_train_reference.py, whose `fingerprint` runs here): refactoring a trainer
    must not change what it trains. DESIGN section 9: behaviour is pinned in float64 at
    tolerances, never by a digest of float32 results (valid on one CPU only); training pins
    keep integers exact and floats within tolerance (`train_mismatch`)."""
    kind, fields = reference.REFERENCE_RUNS[name]
    assert train_mismatch(reference.fingerprint(kind, fields, tmp_path), TRAIN_PINS[name]) == []
    assert torch.get_default_dtype() == torch.float32  # restored after the run


@pytest.mark.pin
@pytest.mark.parametrize("name", ["static", "graphvs-A-hybrid"])
def test_lr_times_1_01_fails_the_training_pin_in_the_weights_and_losses(tmp_path, name):
    kind, fields = reference.REFERENCE_RUNS[name]
    lr = reference.config(kind, fields).lr
    found = train_mismatch(
        reference.fingerprint(kind, {**fields, "lr": 1.01 * lr}, tmp_path), TRAIN_PINS[name]
    )
    assert any(f.startswith("weights ") for f in found), found
    assert any(f.startswith("rows[") and ".loss:" in f for f in found), found


@pytest.mark.parametrize("name", ["static", "graphvs-A-hybrid"])
def test_a_float64_reference_run_computes_in_float64_throughout(tmp_path, name):
    """What the float64 pins rely on: under a float64 default dtype every torch op of a run is
    float64, the replay buffer's frames, the collector's and the sequence trainer's
    observations included (they follow the policy's dtype)."""
    kind, fields = reference.REFERENCE_RUNS[name]
    with FloatDtypes() as seen:
        reference.fingerprint(kind, fields, tmp_path)
    assert seen == {torch.float64}


# A tiny online run that shows learning in ~10-20 s on 2 loaded cores. The "w/ Pose" input makes
# the expert map nearly linear, so ~900 updates of a width-128 net already servo; without the
# pose, this budget is far too small (measured: paper-criterion SR 0-10 %, primary 0 %).
# The primary criterion (TE < 1 cm, RE < 1 deg) needs a longer run than a unit test allows
# (measured 0-5 % on these episodes), so the test pins the paper's criterion (TE < 5 cm,
# RE < 3 deg; measured 75-95 % for training seeds 0-1, 0 % untrained) and the median final TE
# (measured 14-18x lower than untrained; the mean is dominated by the few feature losses).
TINY_ONLINE = TrainConfig(
    head="diffusion",
    objective="flow",
    with_pose=True,
    frames=8192,
    num_envs=256,
    frames_per_update=8,
    warmup_frames=1024,
    width=128,
    depth=2,
    horizon=1,
    batch_size=128,
    lr=3e-3,
    ema_decay=None,
    expert_fraction=0.5,
    eval_every=10**9,
    eval_trials=4,
    checkpoint_every=10**9,
)


def test_tiny_online_run_improves_success_over_the_untrained_policy(tmp_path):
    untrained = evaluate(build_policy(TINY_ONLINE), "A", trials=20, seed=3, progress=False)
    run = Run(TINY_ONLINE, tmp_path, progress=False)
    policy = run.train()
    assert run.frames == 8192 and run.learner.updates == TINY_ONLINE.total_updates == 896
    trained = evaluate(policy, "A", trials=20, seed=3, progress=False)
    assert untrained.sr_paper == 0.0
    assert trained.sr_paper >= 0.3
    assert np.median(trained.te) < 0.2 * np.median(untrained.te)
    assert trained.feature_losses < untrained.feature_losses
    # the run left a loadable policy and its logs
    loaded = ServoPolicy.load(tmp_path / "policy")
    assert loaded.meta["train"] == TINY_ONLINE.to_dict()
    log = json.loads((tmp_path / "log.json").read_text())
    assert log["config"] == TINY_ONLINE.to_dict() and log["rows"][-1]["frames"] == 8192
    assert {"loss", "frames_per_s", "val_sr"} <= set(log["rows"][-1])
    assert (tmp_path / "log.csv").read_text().splitlines()[0].count(",") >= 5


class Killed(Exception):
    pass


class KilledAfterFirstCheckpoint(Run):
    """A run that dies right after writing its first resume checkpoint."""

    def _save_resume(self) -> None:
        super()._save_resume()
        raise Killed


TINY_RESUME = TrainConfig(
    frames=1024,
    num_envs=16,
    frames_per_update=8,
    warmup_frames=128,
    width=32,
    depth=1,
    horizon=2,
    batch_size=32,
    ema_decay=0.9,
    eval_every=10**9,
    eval_trials=2,
    checkpoint_every=256,
)


def test_resume_continues_the_step_count_and_gives_the_same_next_batch(tmp_path):
    killed = KilledAfterFirstCheckpoint(TINY_RESUME, tmp_path, progress=False)
    with pytest.raises(Killed):
        killed.train()
    assert killed.frames == 256 and killed.learner.updates == (256 - 128) // 8
    resumed = Run(TINY_RESUME, tmp_path, progress=False)
    assert resumed.frames == killed.frames
    assert resumed.learner.updates == killed.learner.updates
    for name, module in (("policy", "policy"), ("ema", "ema")):
        ref = getattr(killed.learner, module).state_dict()
        got = getattr(resumed.learner, module).state_dict()
        assert all(torch.equal(ref[k], got[k]) for k in ref), name
    ref_opt = killed.learner.optimizer.state_dict()["state"]
    got_opt = resumed.learner.optimizer.state_dict()["state"]
    assert ref_opt.keys() == got_opt.keys()
    for i in ref_opt:
        assert all(
            torch.equal(torch.as_tensor(ref_opt[i][k]), torch.as_tensor(got_opt[i][k]))
            for k in ref_opt[i]
        )
    assert len(resumed.buffer) == len(killed.buffer) == 256
    assert resumed.buffer.cursor == killed.buffer.cursor
    for _ in range(2):
        a, b = killed.buffer.sample(32), resumed.buffer.sample(32)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    resumed.train()  # continues to the end of the budget, not from zero
    assert resumed.frames == 1024 and resumed.learner.updates == TINY_RESUME.total_updates
    with pytest.raises(ValueError, match="another config"):
        Run(TINY_RESUME.replace(lr=2 * TINY_RESUME.lr), tmp_path, progress=False)
    again = Run(TINY_RESUME, tmp_path, progress=False)  # a finished run stays finished
    assert (again.frames, again.learner.updates) == (1024, TINY_RESUME.total_updates)


TINY_FOLDER = TrainConfig(  # a log row every 32 frames, a resume checkpoint every 48
    frames=96,
    num_envs=8,
    frames_per_update=8,
    warmup_frames=32,
    width=16,
    depth=1,
    horizon=2,
    batch_size=16,
    ema_decay=0.9,
    eval_every=10**9,
    eval_trials=1,
    log_every=32,
    checkpoint_every=48,
)


def _killed_run(out) -> None:
    with pytest.raises(Killed):
        KilledAfterFirstCheckpoint(TINY_FOLDER, out, progress=False).train()


def test_log_rows_keep_their_cadence_across_a_resume(tmp_path):
    _killed_run(tmp_path)  # dies at 48 frames, between the rows at 32 and 64
    run = Run(TINY_FOLDER, tmp_path, progress=False)
    assert run.frames == 48
    run.train()
    assert [r["frames"] for r in run.rows] == [32, 64, 96]


def test_a_run_folder_is_locked_against_a_second_writer(tmp_path):
    first = RunFolder(tmp_path)
    with pytest.raises(RunFolderLocked, match="in use by another training process"):
        Run(TINY_FOLDER, tmp_path, progress=False)
    first.close()
    Run(TINY_FOLDER, tmp_path, progress=False).close()


def test_a_rerun_that_finds_no_resume_state_says_so(tmp_path):
    (tmp_path / "log.json").write_text("{}")
    with pytest.warns(UserWarning, match="no resume state .*starting from frame 0"):
        Run(TINY_FOLDER, tmp_path, progress=False).close()


def _checkpoint(out):
    return out / "resume" / (out / "resume" / "CURRENT").read_text().strip()


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda d: (d / "buffer.npz").unlink(), r"buffer.npz is missing \(listed in"),
        (lambda d: (d / "learner.json").unlink(), r"learner.json is missing \(listed in"),
        (
            lambda d: (d / "buffer.npz").write_bytes((d / "buffer.npz").read_bytes()[:100]),
            "buffer.npz is truncated or altered",
        ),
        (lambda d: (d / "MANIFEST.json").write_text("{"), "MANIFEST.json: not a"),
        (lambda d: (d.parent / "CURRENT").write_text("elsewhere"), "names 'elsewhere'"),
    ],
)
def test_a_damaged_resume_checkpoint_is_refused_naming_the_file(tmp_path, damage, match):
    _killed_run(tmp_path)
    damage(_checkpoint(tmp_path))
    with pytest.raises(ValueError, match=match):
        Run(TINY_FOLDER, tmp_path, progress=False)
    RunFolder(tmp_path).close()  # the failed attempt released the lock


def test_the_default_checkpoint_cadence_bounds_the_lost_work():
    assert TrainConfig().checkpoint_every <= 50_000
    assert SequenceConfig().checkpoint_every <= 20_000


def test_static_run_collects_once_then_trains_epochs_and_resumes_without_recollecting(
    tmp_path, servo_obs
):
    cfg = TrainConfig(
        static=True,
        frames=256,
        num_envs=16,
        epochs=2,
        width=32,
        depth=1,
        horizon=2,
        batch_size=32,
        ema_decay=None,
        eval_trials=2,
    )
    killed = KilledAfterFirstCheckpoint(cfg, tmp_path, progress=False)
    with pytest.raises(Killed):  # dies right after the dataset is saved
        killed.train()
    assert killed.frames == len(killed.buffer) == 256 and killed.learner.updates == 0
    run = Run(cfg, tmp_path, progress=False)
    assert run.frames == 256
    held = run.buffer.gather(np.arange(256))
    ref = killed.buffer.gather(np.arange(256))
    assert all(torch.equal(held[k], ref[k]) for k in ref)
    policy = run.train()
    assert run.frames == 256 and run.learner.updates == cfg.total_updates == 16
    losses = [r["loss"] for r in run.rows]
    assert len(losses) == 2 and all(np.isfinite(losses))  # one log row per epoch
    loaded = ServoPolicy.load(tmp_path / "policy")
    obs = servo_obs(3, seed=4)
    policy.reset()
    np.testing.assert_array_equal(loaded.act(obs), policy.act(obs))


def test_init_fine_tunes_from_a_checkpoint_of_the_same_architecture():
    cfg = preset("regression")
    start = ServoPolicy.load(cfg.init)
    policy = build_policy(cfg)
    for name, tensor in start.state_dict().items():
        assert torch.equal(policy.state_dict()[name], tensor)
    assert policy.n_act == 1 and policy.meta["observation"]["name"] == "detector"
    with pytest.raises(ValueError, match="does not match the architecture"):
        build_policy(cfg.replace(width=64))


def test_the_run_log_records_the_observation_model_with_its_parameters(tmp_path):
    cfg = TINY_RESUME.replace(frames=256, observation="detector", log_every=128)
    Run(cfg, tmp_path / "run", progress=False).train()
    log = json.loads((tmp_path / "run" / "log.json").read_text())
    assert log["config"]["observation"] == "detector"
    assert log["observation"]["name"] == "detector" and "bias_px" in log["observation"]["params"]


def test_train_config_takes_the_predictions_each_diffusion_objective_has():
    assert TrainConfig(objective="ddpm", prediction="data").prediction == "data"
    assert TrainConfig(objective="flow", prediction="velocity").prediction == "velocity"
    with pytest.raises(ValueError, match="unknown ddpm prediction"):
        TrainConfig(objective="ddpm", prediction="velocity")
    with pytest.raises(ValueError, match="diffusion head only"):
        TrainConfig(head="regression", prediction="data")


def test_train_takes_a_configs_run_folder_second_or_as_out(monkeypatch, tmp_path):
    from diffhead.train import trainer

    class FakeRun:  # records where it would train, trains nothing
        def __init__(self, config, out, *, policy, progress):
            self.out = out

        def train(self):
            return self.out

    monkeypatch.setattr(trainer, "Run", FakeRun)
    cfg = TrainConfig(width=16, depth=1, frames=10, warmup_frames=0)
    assert trainer.train(cfg, out=tmp_path / "a", progress=False) == tmp_path / "a"
    assert trainer.train(cfg, str(tmp_path / "b"), progress=False) == tmp_path / "b"
    with pytest.raises(TypeError, match="got both"):
        trainer.train(cfg, tmp_path / "c", out=tmp_path / "d", progress=False)


def test_a_residual_policy_is_refused_by_a_static_run(tmp_path):
    from diffhead.train import train

    policy = build_policy(TrainConfig(width=16, depth=1, residual="pnp-hybrid"))
    static = TrainConfig(static=True, frames=64, warmup_frames=0, batch_size=32, epochs=1)
    with pytest.raises(ValueError, match="residual applies to online runs only"):
        train(policy, static, out=tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()  # refused before anything was written
