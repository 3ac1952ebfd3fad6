"""Pin what tiny training runs produce, bit for bit (run from the repository root).

    python tests/data/record_train_reference.py   # rewrites train_reference.json

`train_reference.json` holds, for each tiny config of `REFERENCE_RUNS` (online, static and
sequence runs, one and several sampling sets, log, validation and checkpoint cuts inside the
budget), a SHA-256 of the published and the trained weights and of the log rows (wall-clock
fields left out). `tests/test_train.py` retrains each config and compares: a refactor of the
trainers that changes any weight or logged value by one bit fails there. Rewrite the pins only
for a change that is meant to change training results, and say so where the change is made.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

import torch

PINS = Path(__file__).with_name("train_reference.json")
WALL_CLOCK = ("elapsed_s", "frames_per_s")

# objective "flow": these pins were recorded when flow was the default
_NET = {
    "objective": "flow",
    "width": 32,
    "depth": 1,
    "horizon": 2,
    "batch_size": 32,
    "num_envs": 16,
}
_GRAPH = {"num_envs": 3, "tbptt": 2, "hidden": 16, "warmup": 1, "eval_trials": 2}

REFERENCE_RUNS: dict[str, tuple[str, dict]] = {
    "online-AB": (
        "online",
        {**_NET, "sampling": "AB", "frames": 512, "frames_per_update": 8, "ema_decay": 0.9}
        | {"warmup_frames": 128, "log_every": 128, "eval_every": 256, "eval_trials": 2}
        | {"checkpoint_every": 256},
    ),
    "static": (
        "online",
        {**_NET, "static": True, "frames": 256, "epochs": 2, "ema_decay": None}
        | {"eval_trials": 2, "checkpoint_every": 128},
    ),
    "graphdiffvs-ABC": (
        "sequence",
        {**_GRAPH, "backbone": "graphdiffvs", "width": 16, "depth": 1, "frames": 36}
        | {"sampling": ("A", "B", "C"), "eval_every": 18, "log_every": 6}
        | {"checkpoint_every": 12},
    ),
    "graphvs-A-hybrid": (
        "sequence",
        {**_GRAPH, "backbone": "graphvs", "teacher": "hybrid", "frames": 24}
        | {"sampling": ("A",), "eval_every": 12, "log_every": 6, "checkpoint_every": 12},
    ),
}
"""name -> (trainer, config fields): online, static and sequence runs, one and several
sampling sets, with log, validation and checkpoint cuts inside each budget."""


def config(kind: str, fields: dict):
    """The TrainConfig or SequenceConfig of one reference run."""
    from diffhead.train import TrainConfig
    from diffhead.train.sequence import SequenceConfig

    return (TrainConfig if kind == "online" else SequenceConfig)(**fields)


def weights_sha256(module: torch.nn.Module) -> str:
    """SHA-256 of every tensor of a state dict, in name order (names, dtypes and bytes)."""
    h = hashlib.sha256()
    for name, value in sorted(module.state_dict().items()):
        t = value.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def rows_sha256(rows: list[dict]) -> str:
    """SHA-256 of the log rows without their wall-clock fields (JSON, sorted keys)."""
    kept = [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in rows]
    return hashlib.sha256(json.dumps(kept, sort_keys=True).encode()).hexdigest()


def fingerprint(kind: str, fields: dict, out: Path) -> dict:
    """Train one reference run into `out`; its pins (and two readable figures)."""
    from diffhead.train import train
    from diffhead.train.sequence import train_sequence

    cfg = config(kind, fields)
    policy = (train if kind == "online" else train_sequence)(cfg, out, progress=False)
    log = json.loads((out / "log.json").read_text())
    rows = log["rows"]
    return {
        "published_sha256": weights_sha256(policy),
        "rows_sha256": rows_sha256(rows),
        "frames": [r["frames"] for r in rows],
        "last_loss": rows[-1]["loss"],
    }


def main() -> None:
    torch.set_num_threads(1)  # as the tests run (tests/conftest.py)
    pins = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, (kind, fields) in REFERENCE_RUNS.items():
            pins[name] = fingerprint(kind, fields, Path(tmp) / name)
            print(name, pins[name], file=sys.stderr)
    PINS.write_text(json.dumps(pins, indent=1) + "\n")
    print(f"wrote {PINS}")


if __name__ == "__main__":
    main()
