"""Nothing silently wrong: bad configs, diverged training, run folders, head inputs and CLI input
are refused with an error that names what was expected (issue 12, items 1, 4, 5, 9, 10, 11 and
13). The items' ServoObs, ServoPolicy, codec and camera tests are in test_obs.py,
test_policy.py, test_codec.py and test_camera.py."""

from __future__ import annotations

import json
import math

import pytest
import torch

from diffhead.adapters import ServoPolicy
from diffhead.cli import main
from diffhead.sim import ServoEnv
from diffhead.train import Collector, Learner, Run, TrainConfig
from diffhead.train.runlog import RunFolder, RunFolderLocked
from diffhead.train.sequence import SequenceConfig

# ---------------------------------------------------------------- configs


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


# ---------------------------------------------------------------- divergence


class _NanPolicy(torch.nn.Module):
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
    from diffhead.train import build_policy

    policy = build_policy(TrainConfig(width=16, depth=1, horizon=2))
    collector = Collector(ServoEnv(2, "A"), policy, horizon=2)
    weights = {k: v.clone() for k, v in policy.state_dict().items()}
    name = next(k for k, v in weights.items() if v.is_floating_point())
    weights[name].view(-1)[0] = math.nan
    with pytest.raises(FloatingPointError, match=f"training diverged: .*{name}"):
        collector.load_weights(weights)


# ---------------------------------------------------------------- run folders


TINY = TrainConfig(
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


class _Killed(Exception):
    pass


class _KilledAfterFirstCheckpoint(Run):
    def _save_resume(self) -> None:
        super()._save_resume()
        raise _Killed


def _killed_run(out) -> None:
    with pytest.raises(_Killed):
        _KilledAfterFirstCheckpoint(TINY, out, progress=False).train()


def test_log_rows_keep_their_cadence_across_a_resume(tmp_path):
    _killed_run(tmp_path)  # dies at 48 frames, between the rows at 32 and 64
    run = Run(TINY, tmp_path, progress=False)
    assert run.frames == 48
    run.train()
    assert [r["frames"] for r in run.rows] == [32, 64, 96]


def test_a_run_folder_is_locked_against_a_second_writer(tmp_path):
    first = RunFolder(tmp_path)
    with pytest.raises(RunFolderLocked, match="in use by another training process"):
        Run(TINY, tmp_path, progress=False)
    first.close()
    Run(TINY, tmp_path, progress=False).close()


def test_a_rerun_that_finds_no_resume_state_says_so(tmp_path):
    (tmp_path / "log.json").write_text("{}")
    with pytest.warns(UserWarning, match="no resume state .*starting from frame 0"):
        Run(TINY, tmp_path, progress=False).close()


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
        Run(TINY, tmp_path, progress=False)
    RunFolder(tmp_path).close()  # the failed attempt released the lock


def test_the_default_checkpoint_cadence_bounds_the_lost_work():
    assert TrainConfig().checkpoint_every <= 50_000
    assert SequenceConfig().checkpoint_every <= 20_000


# ---------------------------------------------------------------- the command line


def test_cli_library_errors_print_one_line_and_exit_2(capsys, tmp_path):
    with pytest.raises(SystemExit) as err:
        main(["eval", "--checkpoint", str(tmp_path / "nothing")])
    assert err.value.code == 2
    out = capsys.readouterr().err
    assert out.startswith("diffhead: error: no checkpoint at") and "Traceback" not in out
    with pytest.raises(SystemExit) as err:
        main(["train", "--out", str(tmp_path / "run"), "--frames", "100", "--quiet"])
    assert err.value.code == 2
    assert "diffhead: error: warmup_frames must be in [0, frames)" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv", [["--threads", "0", "demo"], ["demo", "--threads", "0"], ["demo", "--threads", "two"]]
)
def test_cli_threads_must_be_a_positive_int_before_or_after_the_verb(capsys, argv):
    with pytest.raises(SystemExit) as err:
        main(argv)
    assert err.value.code == 2
    assert "argument --threads: must be an int >= 1" in capsys.readouterr().err


def test_cli_threads_after_the_verb_and_checkpoint_every_reach_the_run(monkeypatch, tmp_path):
    import diffhead.train

    seen = {}

    def fake_train(cfg, out, *, progress):
        seen["cfg"], seen["threads"] = cfg, torch.get_num_threads()
        return ServoPolicy.load("regression")

    monkeypatch.setattr(diffhead.train, "train", fake_train)
    before = torch.get_num_threads()
    try:
        main(
            [
                "train",
                "--out",
                str(tmp_path),
                "--checkpoint-every",
                "1234",
                "--threads",
                "2",
                "--quiet",
            ]
        )
    finally:
        torch.set_num_threads(before)
    assert seen["cfg"].checkpoint_every == 1234 and seen["threads"] == 2
    assert json.dumps(seen["cfg"].to_dict())


@pytest.fixture
def fake_trainers(monkeypatch):
    """Both trainers replaced by a recorder: the configs the CLI builds, no training."""
    import diffhead.train
    import diffhead.train.sequence

    seen = []

    def fake(cfg, out, *, progress):
        seen.append(cfg)
        return ServoPolicy.load("regression")

    monkeypatch.setattr(diffhead.train, "train", fake)
    monkeypatch.setattr(diffhead.train.sequence, "train_sequence", fake)
    return seen


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["--backbone", "graphvs", "--head", "regression"],
            "--head does not apply to --backbone graphvs",
        ),
        (
            ["--backbone", "graphvs", "--with-pose"],
            "--with-pose does not apply to --backbone graphvs",
        ),
        (
            ["--backbone", "graphdiffvs", "--static"],
            "--static does not apply to --backbone graphdiffvs",
        ),
        (
            ["--backbone", "graphvs", "--observation", "exact"],
            "--observation does not apply to --backbone graphvs",
        ),
        (
            ["--backbone", "graphvs", "--preset", "regression"],
            "--preset does not apply to --backbone graphvs",
        ),
        (
            ["--backbone", "graphvs", "--objective", "ddpm", "--n-obs", "2"],
            "--objective --n-obs do not apply to --backbone graphvs",
        ),
        (
            ["--backbone", "graphvs", "--warmup-frames", "10"],
            "--warmup-frames does not apply to --backbone graphvs",
        ),
        (["--init-weights", "cns.pth"], "--init-weights does not apply to --backbone corners"),
        (
            ["--backbone", "corners", "--teacher", "hybrid"],
            "--teacher does not apply to --backbone corners",
        ),
        (["--num-envs", "8"], "--num-envs does not apply to --backbone corners"),
        (["--backbone", "graphvs", "--init", "cns"], "--init needs --init-weights"),
        (["--epochs", "3"], "--epochs applies to --static runs only"),
        (["--static", "--warmup-frames", "10"], "--warmup-frames does not apply to --static runs"),
        (
            ["--head", "regression", "--objective", "ddpm"],
            "--objective does not apply to a regression head",
        ),
        (
            ["--preset", "regression", "--objective", "ddpm"],
            "--objective does not apply to a regression head",
        ),
    ],
)
def test_cli_train_refuses_flags_that_the_backbone_or_verb_would_ignore(
    capsys, tmp_path, fake_trainers, argv, message
):
    with pytest.raises(SystemExit) as err:
        main(["train", *argv, "--out", str(tmp_path), "--quiet"])
    assert err.value.code == 2 and not fake_trainers
    out = capsys.readouterr().err
    assert out.startswith(f"diffhead: error: {message}") and out.count("\n") == 1, out


def test_cli_train_frames_below_the_default_warm_up_names_the_flag_that_sets_it(
    capsys, tmp_path, fake_trainers
):
    with pytest.raises(SystemExit) as err:
        main(["train", "--frames", "5000", "--out", str(tmp_path), "--quiet"])
    assert err.value.code == 2 and not fake_trainers
    out = capsys.readouterr().err
    assert out.startswith("diffhead: error: warmup_frames must be in [0, frames)")
    assert "--warmup-frames" in out
    main(
        ["train", "--frames", "5000", "--warmup-frames", "1000", "--out", str(tmp_path), "--quiet"]
    )
    main(["train", "--backbone", "graphvs", "--init-weights", "w.pth", "--out", str(tmp_path)])
    online, sequence = fake_trainers
    assert (online.frames, online.warmup_frames) == (5000, 1000)
    assert (sequence.init, sequence.init_weights) == ("cns-encoder", "w.pth")


def test_cli_calibrate_detector_honours_threads(monkeypatch, capsys, tmp_path):
    import diffhead.sim.calibrate

    seen = {}

    def fake_measure(*args, **kwargs):
        seen["threads"] = torch.get_num_threads()
        raise ValueError("stopped here")

    monkeypatch.setattr(diffhead.sim.calibrate, "measure_detector", fake_measure)
    before = torch.get_num_threads()
    target = 1 if before != 1 else 2
    try:
        with pytest.raises(SystemExit):
            main(
                ["calibrate-detector", "--out", str(tmp_path / "m.json"), "--threads", str(target)]
            )
    finally:
        torch.set_num_threads(before)
    assert seen["threads"] == target
    assert "diffhead: error: stopped here" in capsys.readouterr().err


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
