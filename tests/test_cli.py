"""The command line: each training verb reads every flag it offers (none is silently ignored)
and refuses the ones its backbone would ignore, its choices are the registered ones, the
deprecated spellings still work and say so, library errors and bad input exit 2 with one
line (for any list of train's words), --threads holds before or after the verb, and results go
where the user says (defaults under the current directory, never into benchmarks/)."""

from __future__ import annotations

import json
import re

import pytest
import torch

from diffhead.adapters import ServoPolicy
from diffhead.cli import build_parser, main
from diffhead.train import TrainConfig
from diffhead.train.sequence import SequenceConfig


def _record_trainers(mp: pytest.MonkeyPatch) -> list:
    """Replace both trainers with a recorder: the configs the CLI builds, in order, no training."""
    import diffhead.train
    import diffhead.train.sequence

    seen = []

    def fake(cfg, out, *, progress):
        seen.append(cfg)
        return ServoPolicy.load("regression")

    mp.setattr(diffhead.train, "train", fake)
    mp.setattr(diffhead.train.sequence, "train_sequence", fake)
    return seen


@pytest.fixture
def trainers(monkeypatch):
    """Both trainers replaced by a recorder of the configs the CLI builds (no training)."""
    return _record_trainers(monkeypatch)


# flag words -> the config fields they set (every flag a training verb offers is here)
TRAIN_FLAGS = [
    (["--preset", "regression-exact"], {"head": "regression"}),
    (["--backbone", "corners"], {"backbone": "corners"}),
    (["--head", "regression"], {"head": "regression"}),
    (["--objective", "ddpm"], {"objective": "ddpm"}),
    (["--objective", "mip"], {"objective": "mip"}),
    (["--with-pose"], {"with_pose": True}),
    (["--with-pose", "--estimate-pose"], {"with_pose": True, "estimate_pose": True}),
    (["--with-pose", "--with-pose-error"], {"with_pose": True, "with_pose_error": True}),
    (
        ["--with-pose", "--with-pose-error", "--rotation-error", "sin"],
        {"with_pose": True, "with_pose_error": True, "rotation_error": "sin"},
    ),
    (["--hard-turns", "0.25"], {"hard_turns": 0.25}),
    (["--observed-teacher-radius", "0.03"], {"observed_teacher_radius": 0.03}),
    (["--residual", "pnp-hybrid"], {"residual": "pnp-hybrid"}),
    (["--static", "--epochs", "3"], {"static": True, "epochs": 3}),
    (["--no-error-features"], {"with_error": False}),
    (["--prediction", "velocity"], {"prediction": "velocity"}),
    (["--frames", "20000", "--warmup-frames", "100"], {"frames": 20000, "warmup_frames": 100}),
    (["--set", "AC"], {"sampling": "AC"}),
    (["--observation", "gaussian:0.5"], {"observation": "gaussian:0.5"}),
    (["--n-obs", "2"], {"n_obs": 2}),
    (["--workers", "2"], {"workers": 2}),
    (["--workers", "1", "--address", "auto"], {"workers": 1, "address": "auto"}),
    (["--seed", "7"], {"seed": 7}),
    (["--checkpoint-every", "1234"], {"checkpoint_every": 1234}),
]
SEQUENCE_FLAGS = [
    (["--backbone", "graphdiffvs"], {"backbone": "graphdiffvs"}),
    (["--backbone", "graphdiffvs", "--width", "128"], {"width": 128}),
    (["--init-weights", "w.pth"], {"init_weights": "w.pth", "init": "cns-encoder"}),
    (["--init-weights", "w.pth", "--init", "cns"], {"init": "cns"}),
    (["--init-weights", "graphvs", "--init", "checkpoint"], {"init": "checkpoint"}),
    (["--observation", "detector"], {"observation": "detector"}),
    (["--backbone", "graphdiffvs", "--objective", "mip"], {"objective": "mip"}),
    (["--num-envs", "6"], {"num_envs": 6}),
    (["--teacher", "hybrid"], {"teacher": "hybrid"}),
    (["--set", "AB", "--num-envs", "4"], {"sampling": ("A", "B")}),
    (["--frames", "4800"], {"frames": 4800}),
    (["--seed", "3"], {"seed": 3}),
    (["--checkpoint-every", "960"], {"checkpoint_every": 960}),
]


def _offered(verb: str) -> set[str]:
    """The flags `diffhead <verb> --help` shows."""
    sub = next(a for a in build_parser()._actions if a.dest == "verb").choices[verb]
    return {
        s
        for a in sub._actions
        if a.help != "==SUPPRESS==" and a.option_strings
        for s in a.option_strings
        if s.startswith("--")
    } - {"--help", "--out", "--quiet", "--threads"}


@pytest.mark.parametrize(
    ("verb", "table", "config"),
    [("train", TRAIN_FLAGS, TrainConfig), ("train-sequence", SEQUENCE_FLAGS, SequenceConfig)],
)
def test_every_flag_of_a_training_verb_reaches_its_config(tmp_path, trainers, verb, table, config):
    assert _offered(verb) == {w for words, _ in table for w in words if w.startswith("--")}
    for words, fields in table:
        assert main([verb, *words, "--out", str(tmp_path), "--quiet"]) == 0
        cfg = trainers.pop()
        assert type(cfg) is config
        assert {k: getattr(cfg, k) for k in fields} == fields, words


def test_train_sequence_refuses_a_head_width_for_graphvs(capsys, tmp_path, trainers):
    with pytest.raises(SystemExit) as err:
        main(["train-sequence", "--width", "128", "--out", str(tmp_path)])
    assert err.value.code == 2 and not trainers
    assert "applies to graphdiffvs only" in capsys.readouterr().err


@pytest.mark.parametrize("words", [["--with-pose"], ["--head", "regression"], ["--n-obs", "2"]])
def test_train_sequence_has_no_online_flags(capsys, tmp_path, trainers, words):
    with pytest.raises(SystemExit) as err:
        main(["train-sequence", *words, "--out", str(tmp_path)])
    assert err.value.code == 2 and not trainers
    assert f"unrecognized arguments: {words[0]}" in capsys.readouterr().err


def test_the_deprecated_train_backbone_spelling_warns_and_trains_the_same(tmp_path, trainers):
    words = ["--frames", "4800", "--teacher", "hybrid", "--init-weights", "w.pth", "--set", "A"]
    with pytest.warns(DeprecationWarning, match="use diffhead train-sequence --backbone graphvs"):
        main(["train", "--backbone", "graphvs", *words, "--out", str(tmp_path)])
    main(["train-sequence", "--backbone", "graphvs", *words, "--out", str(tmp_path)])
    old, new = trainers
    assert old == new and old.sampling == ("A",)


def test_eval_and_compare_write_under_the_current_directory_or_where_told(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    main(["eval", "--controller", "pbvs", "--trials", "1"])
    written = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.json"))
    assert written == ["eval_out/eval-pbvs-A-exact.json"]
    told = tmp_path / "mine" / "report.json"
    main(["eval", "--controller", "pbvs", "--trials", "1", "--out", str(told)])
    assert json.loads(told.read_text())["summary"]["sr"] == 1.0
    with pytest.warns(DeprecationWarning, match="compare --backbone is deprecated"):
        main(["compare", "--backbone", "graphvs", "--sets", "A", "--trials", "1", "--quiet"])
    assert (tmp_path / "compare_out" / "table3.json").is_file()
    assert not (tmp_path / "benchmarks").exists()
    assert "wrote compare_out/table3.json" in capsys.readouterr().out


def test_eval_averages_draws_and_filters_twists_when_asked(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["eval", "--checkpoint", "diffusionvs-shortcut-pnp-abc", "--trials", "2"]
    main(argv + ["--samples", "2", "--visibility-filter"])
    name = "eval-diffusionvs-shortcut-pnp-abc-samples2-visibility-A-exact.json"
    out = tmp_path / "eval_out" / name
    policy = json.loads(out.read_text())["config"]["policy"]
    assert policy.startswith("VisibilityFilter(ServoPolicy(") and "margin_px=10.0" in policy
    main(argv + ["--n-act", "2", "--max-steps", "3"])
    name = "eval-diffusionvs-shortcut-pnp-abc-nact2-steps3-A-exact.json"
    assert "n_act=2" in json.loads((tmp_path / "eval_out" / name).read_text())["config"]["policy"]
    main(["eval", "--controller", "pbvs", "--trials", "2", "--max-steps", "3"])
    report = json.loads((tmp_path / "eval_out" / "eval-pbvs-steps3-A-exact.json").read_text())
    assert report["config"]["max_steps"] == 3 and max(report["episodes"]["steps"]) == 3
    for bad, match in (
        (["--samples", "0"], "samples must be an int"),
        (["--max-steps", "0"], "max_steps must be an int >= 1"),
        (["--n-act", "9"], "n_act must be in [1, horizon=8]"),
        (["--checkpoint", "regression", "--samples", "2"], "averages draws of a diffusion head"),
    ):
        with pytest.raises(SystemExit) as err:
            main(argv + bad)
        assert err.value.code == 2 and match in capsys.readouterr().err
    for flag in ("--samples", "--n-act"):
        with pytest.raises(SystemExit):
            main(["eval", "--controller", "pbvs", flag, "2"])
        assert f"{flag} applies to a --checkpoint, not a controller" in capsys.readouterr().err


def test_compare_help_offers_no_backbone_choice():
    sub = next(a for a in build_parser()._actions if a.dest == "verb").choices["compare"]
    assert "--backbone" not in sub.format_help()


def test_the_cli_offers_what_is_registered(capsys):
    for flag, names in (
        ("--backbone", "corners graphvs graphdiffvs"),
        ("--head", "diffusion regression"),
    ):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["train", flag, "nope", "--out", "x"])
        assert re.sub("[',]", "", capsys.readouterr().err).endswith(f"(choose from {names})\n")


# ---------------------------------------------------------------- errors, threads, refused flags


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
    capsys, tmp_path, trainers, argv, message
):
    with pytest.raises(SystemExit) as err:
        main(["train", *argv, "--out", str(tmp_path), "--quiet"])
    assert err.value.code == 2 and not trainers
    out = capsys.readouterr().err
    assert out.startswith(f"diffhead: error: {message}") and out.count("\n") == 1, out


def test_cli_train_frames_below_the_default_warm_up_names_the_flag_that_sets_it(
    capsys, tmp_path, trainers
):
    with pytest.raises(SystemExit) as err:
        main(["train", "--frames", "5000", "--out", str(tmp_path), "--quiet"])
    assert err.value.code == 2 and not trainers
    out = capsys.readouterr().err
    assert out.startswith("diffhead: error: warmup_frames must be in [0, frames)")
    assert "--warmup-frames" in out
    main(
        ["train", "--frames", "5000", "--warmup-frames", "1000", "--out", str(tmp_path), "--quiet"]
    )
    main(["train", "--backbone", "graphvs", "--init-weights", "w.pth", "--out", str(tmp_path)])
    online, sequence = trainers
    assert (online.frames, online.warmup_frames) == (5000, 1000)
    assert (sequence.init, sequence.init_weights) == ("cns-encoder", "w.pth")


@pytest.mark.parametrize(
    ("verb", "argv", "message"),
    [
        ("train", ["--n-obs", "100000"], r"n_obs must be an int in \[1, 1024\], got 100000"),
        ("train", ["--seed", "99999999999999999999999"], "TrainConfig.seed must be an int"),
        ("train", ["--seed", "4294967296"], r"seed must be an int in \[0, 4294967295\]"),
        ("train", ["--frames", "1" + "0" * 30], "TrainConfig.frames must be an int"),
        ("train", ["--checkpoint-every", "9" * 20], "TrainConfig.checkpoint_every must be"),
        ("train-sequence", ["--seed", "9" * 23], "SequenceConfig.seed must be an int"),
        ("train-sequence", ["--num-envs", "9" * 12], r"num_envs must be an int in \[1, "),
        ("train", ["--out", ""], "argument --out: must name the run folder, got ''"),
        ("train-sequence", ["--out", ""], "argument --out: must name the run folder"),
    ],
    ids=[
        "n-obs",
        "seed-huge",
        "seed-33-bit",
        "frames-huge",
        "checkpoint-every-huge",
        "sequence-seed-huge",
        "sequence-num-envs-huge",
        "out-empty",
        "sequence-out-empty",
    ],
)
def test_cli_training_arguments_are_refused_naming_the_field_before_any_write(
    capsys, tmp_path, monkeypatch, verb, argv, message
):
    """Not through the recorder: the real trainers, which must refuse before they make the
    run folder or its lock (the probe's --n-obs 100000 left both behind)."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as err:
        main([verb, "--out", "run", *argv, "--quiet"])
    assert err.value.code == 2
    out = capsys.readouterr().err
    assert re.search(message, out) and "Traceback" not in out, out
    assert not list(tmp_path.iterdir())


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


# ---------------------------------------------------------------- any list of words

CLI_WORDS = [
    "train",
    "--frames",
    "--epochs",
    "--seed",
    "--set",
    "--head",
    "--objective",
    "--static",
    "--with-pose",
    "--checkpoint-every",
    "--threads",
    "--backbone",
    "--num-envs",
    "--preset",
    "--quiet",
    "0",
    "1",
    "-1",
    "2.5",
    "1e9",
    "nan",
    "100000",
    "A",
    "D",
    "flow",
    "ddpm",
    "regression",
    "graphvs",
    "graphdiffvs",
    "corners",
    "diffusionvs",
    "x",
]
"""What the property below draws train's arguments from: its flags, and values valid for some
flags, for none, or of the wrong type."""


def test_cli_train_with_any_arguments_runs_or_exits_2_with_one_error_line(tmp_path_factory):
    """A property (hypothesis, the `dev` extra; the number of cases comes from the profile in
    tests/conftest.py): up to 8 of CLI_WORDS after `train` either reach a trainer or exit 2."""
    hypothesis = pytest.importorskip("hypothesis")
    from hypothesis import strategies as st

    @hypothesis.given(argv=st.lists(st.sampled_from(CLI_WORDS), max_size=8))
    def check(argv):
        out = tmp_path_factory.mktemp("cli")
        before = torch.get_num_threads()
        with pytest.MonkeyPatch.context() as mp:
            seen = _record_trainers(mp)  # the config is what is fuzzed, not a whole run
            try:
                code = main(["train", *argv, "--out", str(out)])
            except SystemExit as exit_:
                code = exit_.code
            finally:
                torch.set_num_threads(before)
        assert code in (0, 2)
        assert (code == 0) == bool(seen)

    check()


def test_compare_writes_its_table_whole_or_not_at_all(tmp_path, monkeypatch):
    import diffhead.serialization

    written = []
    real = diffhead.serialization.atomic_write

    def recording(path, data):
        written.append(str(path))
        return real(path, data)

    monkeypatch.setattr(diffhead.serialization, "atomic_write", recording)
    out = tmp_path / "t3.json"
    main(["compare", "--sets", "A", "--trials", "1", "--quiet", "--out", str(out)])
    assert written == [str(out)] and json.loads(out.read_text())["checkpoints"]


@pytest.mark.parametrize("flags", [["--refine", "subpix"], ["--supersample", "2"]])
def test_calibrate_detector_camera_refuses_refine_and_supersample(capsys, tmp_path, flags):
    from diffhead.sim.detect import REFINE_METHODS

    if flags[0] == "--refine":
        flags = ["--refine", REFINE_METHODS[-1]]
    with pytest.raises(SystemExit):
        main(["calibrate-detector", "--camera", "--out", str(tmp_path / "m.json"), *flags])
    err = capsys.readouterr().err
    assert f"{flags[0]} does not apply to calibrate-detector --camera" in err
    assert not list(tmp_path.iterdir())


def test_calibrate_detector_keeps_its_refine_and_supersample_defaults(monkeypatch, tmp_path):
    import diffhead.sim.calibrate
    from diffhead.sim.detect import DEFAULT_REFINE

    seen = {}

    def fake_measure(*args, **kwargs):
        seen.update(kwargs)
        raise ValueError("stopped here")

    monkeypatch.setattr(diffhead.sim.calibrate, "measure_detector", fake_measure)
    with pytest.raises(SystemExit):
        main(["calibrate-detector", "--out", str(tmp_path / "m.json")])
    assert seen["refine"] == DEFAULT_REFINE and seen["supersample"] == 1
