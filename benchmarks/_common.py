"""Helpers shared by the benchmark scripts: JSON output next to the config that produced it, and
the path of the official CNS weights."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from diffhead.serialization import atomic_write_json

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"

CNS_WEIGHTS = Path(
    os.environ.get("DIFFHEAD_CNS_WEIGHTS", ROOT.parent / "shared" / "cns" / "cns_state_dict.pth")
)
"""The official CNS release weights (`cns_state_dict.pth`, see ../shared/cns/README.md), the
default `--weights` of cns_oracle.py and cns_sr.py; DIFFHEAD_CNS_WEIGHTS overrides it, as for
the tests (tests/conftest.py)."""


def write_result(
    name: str, payload: dict, *, out: str | Path | None = None, key: str | None = None
) -> Path:
    """Write one benchmark's results as JSON, with the benchmark name, the time and the machine.

    The file is `out` (default benchmarks/results/<name>.json). The record is
    {"benchmark": name, "when": local time, "machine": {python, torch, numpy, cpu, threads},
    **payload}. With `key`, the record becomes that key of the file and every other key
    already in the file is kept (a second script adding its part to a first script's file).
    """
    path = Path(out) if out is not None else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "benchmark": name,
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "numpy": np.__version__,
            "cpu": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(),
        },
        **payload,
    }
    if key is not None:
        whole = json.loads(path.read_text()) if path.is_file() else {}
        whole[key] = record
        record = whole
    atomic_write_json(path, record)  # a killed benchmark never leaves half a results file
    print(f"wrote {path}" + (f" (key {key})" if key is not None else ""))
    return path


def median_ms(fn, reps: int, warmup: int = 5) -> float:
    """Median wall time of `fn()` in milliseconds over `reps` calls, after `warmup` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def servo_views(obs) -> list:
    """Views of a fixed scene for timing act(): obs and copies with its current corners moved
    by 1e-9, 2e-9, ..., one more than `control.pnp.board_poses` keeps of its last solves.
    Timed calls cycle through them, so that no call sees a view of the calls just before it,
    as in a servo loop whose view changes every step: a kept view would time that memo
    instead of a PnP."""
    from diffhead.control.pnp import KEPT_CALLS

    return [replace(obs, current=obs.current + 1e-9 * i) for i in range(KEPT_CALLS + 1)]


def markdown_table(header: list[str], rows: list[list]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)
