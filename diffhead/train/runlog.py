"""What every training run writes: the log (JSON + CSV), the resume state, the published policy.

Shared by the online/static `Run` and the GraphVS `SequenceRun`, so both folders look the same:
    policy.safetensors / policy.json    the published (EMA) policy, with the config and last row
    log.json, log.csv                   the config and one row per log interval
    resume/learner.*                    learner + optimizer + counters (+ the run's own extras)
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from diffhead.serialization import load_checkpoint, save_checkpoint

from .learn import Learner


def write_log(out: Path, config: dict, rows: list[dict]) -> None:
    """Rewrite out/log.json and out/log.csv from all rows so far."""
    (out / "log.json").write_text(json.dumps({"config": config, "rows": rows}, indent=2) + "\n")
    keys = sorted({k for r in rows for k in r})
    with open(out / "log.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def save_resume(out: Path, learner: Learner, config: dict, frames: int, rows: list[dict],
                elapsed_s: float) -> None:  # fmt: skip
    """Write out/resume/learner.{safetensors,json} (atomic per file)."""
    state = {"config": config, "frames": frames, "rows": rows, "elapsed_s": elapsed_s}
    save_checkpoint(out / "resume" / "learner", learner.state_tensors(), state)


def load_resume(out: Path, learner: Learner, config: dict) -> dict | None:
    """Restore the learner from out/resume; returns the saved state (frames, rows, elapsed_s)
    or None when there is nothing to resume. A folder of another config is refused."""
    path = out / "resume" / "learner"
    if not path.with_suffix(".json").is_file():
        return None
    tensors, state = load_checkpoint(path)
    if state["config"] != config:
        raise ValueError(f"{path.parent} belongs to a run with another config; use a new --out "
                         "folder or the same config")  # fmt: skip
    learner.load_state_tensors(tensors)
    return state


def publish(out: Path, learner: Learner, config: dict, rows: list[dict]):
    """Save the published (EMA) policy as out/policy with its training config and last row."""
    policy = learner.published().eval()
    policy.meta = {"train": config, "final": rows[-1] if rows else {}}
    policy.save(out / "policy")
    return policy
