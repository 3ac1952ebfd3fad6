"""The command line: each training verb reads every flag it offers (none is silently ignored),
the deprecated spellings still work and say so, and results go where the user says
(defaults under the current directory, never into benchmarks/)."""

from __future__ import annotations

import json

import pytest

from diffhead.adapters import ServoPolicy
from diffhead.cli import build_parser, main
from diffhead.train import TrainConfig
from diffhead.train.sequence import SequenceConfig


@pytest.fixture
def trainers(monkeypatch):
    """Both trainers replaced by a recorder of the configs the CLI builds (no training)."""
    import diffhead.train
    import diffhead.train.sequence

    seen = []

    def fake(cfg, out, *, progress):
        seen.append(cfg)
        return ServoPolicy.load("regression")

    monkeypatch.setattr(diffhead.train, "train", fake)
    monkeypatch.setattr(diffhead.train.sequence, "train_sequence", fake)
    return seen


# flag words -> the config fields they set (every flag a training verb offers is here)
TRAIN_FLAGS = [
    (["--preset", "regression-exact"], {"head": "regression"}),
    (["--backbone", "corners"], {"backbone": "corners"}),
    (["--head", "regression"], {"head": "regression"}),
    (["--objective", "ddpm"], {"objective": "ddpm"}),
    (["--with-pose"], {"with_pose": True}),
    (["--static", "--epochs", "3"], {"static": True, "epochs": 3}),
    (["--no-error-features"], {"with_error": False}),
    (["--prediction", "velocity"], {"prediction": "velocity"}),
    (["--frames", "20000", "--warmup-frames", "100"], {"frames": 20000, "warmup_frames": 100}),
    (["--set", "AC"], {"sampling": "AC"}),
    (["--observation", "gaussian:0.5"], {"observation": "gaussian:0.5"}),
    (["--n-obs", "2"], {"n_obs": 2}),
    (["--seed", "7"], {"seed": 7}),
    (["--checkpoint-every", "1234"], {"checkpoint_every": 1234}),
]
SEQUENCE_FLAGS = [
    (["--backbone", "graphdiffvs"], {"backbone": "graphdiffvs"}),
    (["--init-weights", "w.pth"], {"init_weights": "w.pth", "init": "cns-encoder"}),
    (["--init-weights", "w.pth", "--init", "cns"], {"init": "cns"}),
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


@pytest.mark.parametrize(
    "words", [["--with-pose"], ["--head", "regression"], ["--observation", "exact"]]
)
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


def test_compare_help_offers_no_backbone_choice():
    sub = next(a for a in build_parser()._actions if a.dest == "verb").choices["compare"]
    assert "--backbone" not in sub.format_help()
