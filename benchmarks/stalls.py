"""Where the last misses on Sets B / C end, and whether more time would fix them.

For each row (a `noise.py` row name) and set, the same frozen episodes under `detector`
observations are run with the default step budget and with twice it. Per failed episode it
records its final TE / RE and its TE along the way; per set it records which episodes fail for
which rows. A miss that ends at the same place with twice the steps is a wrong fixed point,
not a slow approach; a miss shared by a learned and a classical row is one the corners
themselves make hard (both read the same detected corners, the goal view's included).

    python benchmarks/stalls.py          # -> results/stalls.json (about 6 min on one core)
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _common import markdown_table, write_result
from noise import run_row

from diffhead.control.defaults import MAX_STEPS

ROWS = ("diffusionvs-shortcut-pnp-abc@samples=8@visibility", "pnp-hybrid", "pnp-pbvs")
CHECKPOINTS = (50, 100, 150, 200)
"""Steps at which a failed episode's TE is recorded."""


def misses(name: str, set_name: str, trials: int, seed: int, max_steps: int) -> dict:
    report = run_row(name, set_name, "detector", trials, seed, max_steps)
    failed = np.flatnonzero(~report.success())
    te = report.traces["te"]
    return {
        "sr": report.sr,
        "failed": failed.tolist(),
        "final_te_mm": [round(1e3 * report.te[i], 2) for i in failed],
        "final_re_deg": [round(report.re[i], 3) for i in failed],
        "te_mm_at": {
            str(k): [round(1e3 * te[i][min(k, len(te[i]) - 1)], 2) for i in failed]
            for k in CHECKPOINTS
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", default=list(ROWS))
    ap.add_argument("--sets", nargs="+", default=["B", "C"])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--name", default="stalls")
    args = ap.parse_args()
    torch.set_num_threads(1)
    budgets = (MAX_STEPS, 2 * MAX_STEPS)
    results: dict[str, dict] = {}
    table = []
    for set_name in args.sets:
        for row in args.rows:
            cells = {b: misses(row, set_name, args.trials, args.seed, b) for b in budgets}
            results.setdefault(set_name, {})[row] = {str(b): c for b, c in cells.items()}
            short, long = cells[budgets[0]], cells[budgets[1]]
            table.append(
                [
                    set_name,
                    row,
                    f"{100 * short['sr']:.0f}",
                    f"{100 * long['sr']:.0f}",
                    " ".join(map(str, short["failed"])),
                    " ".join(f"{t:.0f}" for t in short["final_te_mm"]),
                ]
            )
            print(table[-1], flush=True)
        rows = results[set_name]
        failed = {r: set(rows[r][str(budgets[0])]["failed"]) for r in args.rows}
        results[set_name]["shared"] = {
            f"{a} & {b}": sorted(failed[a] & failed[b])
            for i, a in enumerate(args.rows)
            for b in args.rows[i + 1 :]
        }
    header = ["set", "policy", f"SR % {budgets[0]} steps", f"SR % {budgets[1]} steps"]
    header += ["failed episodes", "their final TE (mm)"]
    print(markdown_table(header, table))
    write_result(
        args.name,
        {
            "config": {
                "trials": args.trials,
                "seed": args.seed,
                "observation": "detector",
                "criterion": "TE < 1 cm and RE < 1 deg",
                "budgets": list(budgets),
                "rows": args.rows,
            },
            "results": results,
            "markdown": markdown_table(header, table),
        },
    )


if __name__ == "__main__":
    main()
