"""Checkpoints as a safetensors weights file plus a JSON config: nothing is ever unpickled.

A checkpoint named `path` is the pair `<stem>.safetensors` and `<stem>.json`, where `stem` is
`path` with a trailing ".safetensors" or ".json" removed: "runs/head", "runs/head.json" and
"runs/head.safetensors" all name the same checkpoint.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from torch import nn

_SUFFIXES = (".safetensors", ".json")


def checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """(weights file, config file) of the checkpoint named `path` (see the module docstring)."""
    p = Path(path)
    stem = p.with_suffix("") if p.suffix in _SUFFIXES else p
    return stem.parent / (stem.name + ".safetensors"), stem.parent / (stem.name + ".json")


def save_checkpoint(
    path: str | os.PathLike, tensors: dict[str, torch.Tensor], config: dict
) -> tuple[Path, Path]:
    """Write `tensors` to <stem>.safetensors and the JSON-serializable `config` to <stem>.json.

    Tensors are saved from CPU copies, bit-exactly. Parent folders are created. Each file is
    written to a temporary name and then renamed, so a crash never leaves half a checkpoint
    file under the final name. Returns the two paths.
    """
    from safetensors.torch import save_file

    weights, cfg = checkpoint_paths(path)
    bad = [k for k, v in tensors.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise TypeError(f"tensors must map names to torch.Tensor; not tensors: {bad}")
    try:
        text = json.dumps(config, indent=2, sort_keys=True)
    except TypeError as err:
        raise TypeError(f"config must be JSON-serializable: {err}") from err
    weights.parent.mkdir(parents=True, exist_ok=True)
    # clone: safetensors refuses tensors that share storage (views, tied weights)
    cpu = {k: v.detach().to("cpu", copy=True).contiguous() for k, v in tensors.items()}
    tmp_w, tmp_c = weights.with_name(weights.name + ".tmp"), cfg.with_name(cfg.name + ".tmp")
    save_file(cpu, str(tmp_w))
    tmp_c.write_text(text + "\n")
    os.replace(tmp_w, weights)
    os.replace(tmp_c, cfg)
    return weights, cfg


def load_checkpoint(
    path: str | os.PathLike, device: str | torch.device = "cpu"
) -> tuple[dict[str, torch.Tensor], dict]:
    """Read the checkpoint named `path`: (tensors on `device`, config dict)."""
    from safetensors.torch import load_file

    weights, cfg = checkpoint_paths(path)
    missing = [str(p) for p in (weights, cfg) if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"checkpoint {path} is incomplete; missing: {', '.join(missing)}")
    return load_file(str(weights), device=str(device)), json.loads(cfg.read_text())


def load_state_dict_strict(module: nn.Module, tensors: dict[str, torch.Tensor]) -> None:
    """Load `tensors` into `module`, or raise ValueError listing every mismatch.

    The keys must be exactly those of `module.state_dict()` with the same shapes; values are
    copied into the module's parameters and buffers (keeping the module's dtype and device).
    """
    expected = module.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    shapes = [
        f"{k}: expected {tuple(expected[k].shape)}, got {tuple(tensors[k].shape)}"
        for k in sorted(set(expected) & set(tensors))
        if expected[k].shape != tensors[k].shape
    ]
    if missing or unexpected or shapes:
        lines = [f"state dict does not match {type(module).__name__}:"]
        if missing:
            lines.append(f"  missing keys: {', '.join(missing)}")
        if unexpected:
            lines.append(f"  unexpected keys: {', '.join(unexpected)}")
        if shapes:
            lines.append("  shape mismatches: " + "; ".join(shapes))
        raise ValueError("\n".join(lines))
    module.load_state_dict(tensors, strict=True)
