"""Checkpoints: safetensors + JSON, bit-exact round trips, strict key checks, never pickle."""

import json

import pytest
import torch
from safetensors.torch import load_file

from diffhead import (
    DiffusionHead,
    RegressionHead,
    load_checkpoint,
    load_state_dict_strict,
    save_checkpoint,
)
from diffhead.heads import ActionHead
from diffhead.serialization import checkpoint_paths


def trained(head: ActionHead) -> ActionHead:
    """A few optimizer steps so the weights are not the seeded initialization."""
    opt = torch.optim.AdamW(head.parameters(), lr=1e-2)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        cond = torch.randn(16, head.cond_dim, generator=g)
        action = torch.rand(16, head.horizon, head.action_dim, generator=g) * 2 - 1
        opt.zero_grad()
        head.loss(cond, action, generator=g).backward()
        opt.step()
    return head


@pytest.mark.parametrize(
    "make",
    [
        lambda: DiffusionHead(5, 4, 3, objective="flow", width=32, depth=2, steps=3),
        lambda: DiffusionHead(5, 4, 3, objective="ddpm", width=32, depth=1, sampler="ddpm"),
        lambda: RegressionHead(5, 4, 3, width=32, depth=2),
    ],
    ids=["flow", "ddpm", "regression"],
)
def test_head_save_load_round_trip_is_bit_exact(tmp_path, make):
    torch.manual_seed(0)
    head = trained(make())
    weights, config = head.save(tmp_path / "sub" / "head")
    assert weights.name == "head.safetensors" and config.name == "head.json"
    loaded = type(head).load(tmp_path / "sub" / "head.json")
    assert loaded.config == head.config
    a, b = head.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    cond = torch.randn(4, 5)
    g = lambda: torch.Generator().manual_seed(1)  # noqa: E731
    assert torch.equal(head.sample(cond, generator=g()), loaded.sample(cond, generator=g()))
    assert type(ActionHead.load(weights)) is type(head)


def test_float64_head_round_trips_in_float64(tmp_path):
    head = RegressionHead(3, 2, width=8, depth=1).double()
    head.save(tmp_path / "h")
    loaded = RegressionHead.load(tmp_path / "h")
    assert next(loaded.parameters()).dtype == torch.float64
    pairs = zip(head.parameters(), loaded.parameters(), strict=True)
    assert all(torch.equal(p, q) for p, q in pairs)


def test_files_are_plain_safetensors_and_json(tmp_path):
    tensors = {"a": torch.arange(6.0).view(2, 3), "b": torch.tensor([1, 2], dtype=torch.int64)}
    tensors["view"] = tensors["a"][0]  # shares storage with "a": saved as its own copy
    save_checkpoint(tmp_path / "ck.safetensors", tensors, {"kind": "x", "n": [1, 2]})
    raw = load_file(str(tmp_path / "ck.safetensors"))
    assert raw.keys() == tensors.keys() and all(torch.equal(raw[k], tensors[k]) for k in raw)
    assert json.loads((tmp_path / "ck.json").read_text()) == {"kind": "x", "n": [1, 2]}
    got, config = load_checkpoint(tmp_path / "ck")
    assert config == {"kind": "x", "n": [1, 2]} and torch.equal(got["b"], tensors["b"])
    assert not list(tmp_path.glob("*.tmp"))


def test_paths_with_or_without_suffix_name_the_same_checkpoint(tmp_path):
    want = (tmp_path / "run.safetensors", tmp_path / "run.json")
    for name in ("run", "run.json", "run.safetensors"):
        assert checkpoint_paths(tmp_path / name) == want
    assert checkpoint_paths("a/run.v2") == (
        checkpoint_paths("a/run.v2.json")[0],
        checkpoint_paths("a/run.v2.safetensors")[1],
    )


def test_strict_loading_lists_missing_unexpected_and_shape_mismatches():
    head = RegressionHead(3, 2, width=8, depth=1)
    tensors = dict(head.state_dict())
    del tensors["trunk.body.out.bias"]
    tensors["trunk.extra"] = torch.zeros(1)
    tensors["trunk.inp_cond.weight"] = torch.zeros(8, 4)
    with pytest.raises(ValueError) as err:
        load_state_dict_strict(head, tensors)
    msg = str(err.value)
    assert "missing keys: trunk.body.out.bias" in msg
    assert "unexpected keys: trunk.extra" in msg
    assert "trunk.inp_cond.weight: expected (8, 3), got (8, 4)" in msg


def test_load_errors(tmp_path):
    RegressionHead(3, 2, width=8, depth=1).save(tmp_path / "reg")
    with pytest.raises(TypeError, match="holds a RegressionHead, not a DiffusionHead"):
        DiffusionHead.load(tmp_path / "reg")
    with pytest.raises(FileNotFoundError, match="missing: .*nothing.safetensors"):
        load_checkpoint(tmp_path / "nothing")
    save_checkpoint(tmp_path / "other", {"a": torch.zeros(1)}, {"format": "something/1"})
    with pytest.raises(ValueError, match="not a head checkpoint"):
        RegressionHead.load(tmp_path / "other")
    with pytest.raises(TypeError, match="JSON-serializable"):
        save_checkpoint(tmp_path / "bad", {"a": torch.zeros(1)}, {"x": object()})
    with pytest.raises(TypeError, match="not tensors: \\['a'\\]"):
        save_checkpoint(tmp_path / "bad", {"a": [1.0]}, {})


# ---------------------------------------------------------------- crash safety and bad files


def _pair(tmp_path, name="ck", value=1.0, n=2):
    tensors = {"w": torch.full((n,), value)}
    save_checkpoint(tmp_path / name, tensors, {"n": n})
    return checkpoint_paths(tmp_path / name)


def test_new_weights_beside_an_old_json_load_as_the_new_checkpoint(tmp_path):
    """A crash between the two renames of a save leaves new weights and the old JSON."""
    weights, cfg = _pair(tmp_path, "old", 1.0, 2)
    new_weights, _ = _pair(tmp_path, "new", 2.0, 3)
    new_weights.replace(weights)  # the weights rename happened, the JSON one did not
    with pytest.warns(UserWarning, match="differs from the config stored inside"):
        tensors, config = load_checkpoint(tmp_path / "old")
    assert config == {"n": 3} and torch.equal(tensors["w"], torch.full((3,), 2.0))
    cfg.unlink()  # a crash before the first JSON ever landed: the weights alone still load
    assert load_checkpoint(tmp_path / "old")[1] == {"n": 3}


def test_both_files_get_the_mode_a_plain_open_gives_and_no_temporary_is_left(tmp_path):
    weights, cfg = _pair(tmp_path)
    (tmp_path / "plain").write_text("x")
    mode = (tmp_path / "plain").stat().st_mode & 0o777
    assert weights.stat().st_mode & 0o777 == cfg.stat().st_mode & 0o777 == mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck.json", "ck.safetensors", "plain"]


def test_bad_checkpoint_files_raise_errors_that_name_the_file(tmp_path):
    weights, cfg = _pair(tmp_path)
    good = weights.read_bytes()
    for broken in (good[: len(good) // 2], b"", b"not safetensors at all"):
        weights.write_bytes(broken)
        with pytest.raises(ValueError, match=f"{weights}: not a readable safetensors file"):
            load_checkpoint(tmp_path / "ck")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(weights))  # no embedded config: the JSON is read
    for text in ("{", "[1, 2]", "\xff"):
        cfg.write_text(text, encoding="latin-1")
        with pytest.raises(ValueError, match=f"{cfg}: "):
            load_checkpoint(tmp_path / "ck")
    cfg.unlink()
    with pytest.raises(FileNotFoundError, match="missing: .*ck.json"):
        load_checkpoint(tmp_path / "ck")


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nan_or_inf_weights_are_refused(tmp_path, bad):
    save_checkpoint(tmp_path / "ck", {"ok": torch.zeros(2), "w": torch.tensor([0.0, bad])}, {})
    with pytest.raises(ValueError, match="ck.safetensors: tensor 'w' holds NaN or inf"):
        load_checkpoint(tmp_path / "ck")


def test_shipped_checkpoints_load_bit_identically_to_their_files():
    from importlib import resources

    from diffhead.adapters import ServoPolicy, shipped_checkpoints

    for name in shipped_checkpoints():
        raw = load_file(str(resources.files("diffhead") / "checkpoints" / f"{name}.safetensors"))
        state = ServoPolicy.load(name).state_dict()
        assert raw.keys() == state.keys() and all(torch.equal(raw[k], state[k]) for k in raw)
