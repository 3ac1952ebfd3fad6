"""Table I: diffusion vs regression, wo/ and w/ pose, equal training budget (shipped
checkpoints, 100 frozen Set-A episodes, seed 0), plus the smoothness figure near the goal.

    python benchmarks/table1.py            # -> benchmarks/results/table1.json
"""

from __future__ import annotations

import argparse

import torch
from _common import markdown_table, write_result

from diffhead.adapters import ServoPolicy
from diffhead.bench import evaluate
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--names", nargs="+", default=list(NAMES))
    args = ap.parse_args()
    torch.set_num_threads(1)
    results, rows = {}, []
    for name in args.names:
        report = evaluate(ServoPolicy.load(name), "A", trials=args.trials, seed=0)
        s = results[name] = report.summary()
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
