"""Table I: diffusion vs regression, wo/ and w/ pose, equal training budget (shipped
checkpoints, 100 frozen Set-A episodes, seed 0), plus the smoothness figure near the goal and
the cause of every miss (`diffhead.bench.failures`).

    python benchmarks/table1.py            # -> benchmarks/results/table1.json
    python benchmarks/table1.py --mip      # with the MIP arm (presets mip, mip-pose) beside

The MIP arm (the Minimal Iterative Policy, `objective="mip"`) is not shipped: `--mip` reads its
run folders, `runs/table1/mip[-pose][-exact]` (trained by `diffhead train --preset
mip-exact --out runs/table1/mip-exact`, then `--preset mip --out runs/table1/mip`, and the same
with `-pose`), at the budget and recipe of the diffusionvs / regression rows.
"""

from __future__ import annotations

import argparse

import torch
from _common import ROOT, markdown_table, write_result

from diffhead.adapters import ServoPolicy
from diffhead.bench import evaluate
from diffhead.bench.failures import failure_table
from diffhead.bench.paper import TABLE_I

NAMES = (
    "diffusionvs",
    "regression",
    "diffusionvs-pose",
    "regression-pose",
    "diffusionvs-exact",
    "regression-exact",
    "diffusionvs-pose-exact",
    "regression-pose-exact",
    "diffusionvs-ddpm",
)
MIP_RUNS = {
    name: f"runs/table1/{name}/policy"
    for name in ("mip-exact", "mip-pose-exact", "mip", "mip-pose")
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--names", nargs="+", default=list(NAMES))
    ap.add_argument("--mip", action="store_true", help="add the MIP arm's rows (MIP_RUNS)")
    args = ap.parse_args()
    sources = {name: name for name in args.names}
    if args.mip:
        sources.update({name: str(ROOT / path) for name, path in MIP_RUNS.items()})
    torch.set_num_threads(1)
    results, rows = {}, []
    for name, source in sources.items():
        report = evaluate(
            ServoPolicy.load(source), "A", trials=args.trials, seed=0, traces=args.trials
        )
        s = results[name] = report.summary()
        s["failures"] = failure_table(report)
        p = TABLE_I.get(name.replace("-ddpm", ""), {})  # the paper's diffusion head is a DDPM
        rows.append(
            [
                name,
                f"{100 * s['sr']:.0f}",
                f"{100 * s['sr_paper']:.0f}",
                f"{100 * (s['te_mean'] or float('nan')):.3f}",
                f"{s['re_mean'] or float('nan'):.3f}",
                s["feature_losses"],
                f"{s['smoothness']:.4f}",
                p.get("sr", "-"),
                p.get("te_cm", "-"),
                p.get("re_deg", "-"),
            ]
        )
        print(name, s)
    table = markdown_table(
        [
            "policy",
            "SR % (1cm/1deg)",
            "SR % (5cm/3deg)",
            "TE cm",
            "RE deg",
            "feature losses",
            "smoothness",
            "paper SR %",
            "paper TE cm",
            "paper RE deg",
        ],
        rows,
    )
    print(table)
    write_result(
        "table1",
        {
            "set": "A",
            "trials": args.trials,
            "seed": 0,
            "note": "TE/RE are means over primary-criterion successes; "
            "smoothness = mean |a_t - a_(t-1)| over the final 20 steps",
            "results": results,
            "markdown": table,
        },
    )


if __name__ == "__main__":
    main()
