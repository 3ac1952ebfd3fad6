"""Resident memory over repeated rendered evaluations (issue 12, item 8: a leaked PyBullet client
per `evaluate` call grew the process by tens of MB each).

`CALLS` calls of `evaluate(policy, "A", trials=1, max_steps=2, observation="rendered")` with
the classical PnP-PBVS controller (no network: only the renderer, the detector and the env are
exercised). RSS (psutil) is read after call `WARM` (when the allocator, the render buffers and
OpenCV have reached their working size) and after the last call; the target is growth within
5 % between the two. Writes benchmarks/results/render_memory.json.
"""

from __future__ import annotations

import gc

import psutil
from _common import write_result

from diffhead.bench import evaluate
from diffhead.control import make_controller

CALLS = 50  # rendered evaluate() calls in all
WARM = 5  # the call after which the reference RSS is read
TARGET = 0.05  # allowed relative RSS growth from call WARM to call CALLS


def rss_mb() -> float:
    """Resident set size of this process in MiB, after a garbage collection (so that garbage
    awaiting collection is not mistaken for a leak)."""
    gc.collect()
    return psutil.Process().memory_info().rss / 2**20


def main() -> None:
    policy = make_controller("pnp-pbvs")
    trace: list[float] = []
    for _ in range(CALLS):
        evaluate(policy, "A", trials=1, max_steps=2, observation="rendered", progress=False)
        trace.append(rss_mb())
    warm, last = trace[WARM - 1], trace[-1]
    growth = (last - warm) / warm
    payload = {
        "controller": "pnp-pbvs",
        "call": {"sampling": "A", "trials": 1, "max_steps": 2, "observation": "rendered"},
        "calls": CALLS,
        "rss_mb_after_call": {str(WARM): round(warm, 1), str(CALLS): round(last, 1)},
        "rss_mb_trace": [round(x, 1) for x in trace],
        "growth": round(growth, 4),
        "target_growth": TARGET,
        "flat": bool(growth <= TARGET),
    }
    print(
        f"RSS after call {WARM}: {warm:.1f} MiB, after call {CALLS}: {last:.1f} MiB "
        f"({100 * growth:+.2f} %, target within {100 * TARGET:.0f} %)"
    )
    write_result("render_memory", payload)


if __name__ == "__main__":
    main()
