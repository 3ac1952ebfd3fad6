"""Table V: online vs static training at an equal frame budget (DiffusionVS, flow); the paper's
Table VI by caption order (`diffhead.bench.paper.TABLE_VI`).

The online arm collects `--frames` frames while the student acts (paper Algorithm 1); each
static arm collects the same number of frames once with the expert driving, then trains for
E epochs over them (three epoch counts, as in the paper's 500 / 1000 / 2000). The paper used
2.4M frames; the default here is smaller so the four arms fit in about half an hour on two
cores. Each arm trains into runs/table5/<arm>/ (resumable), then is evaluated on 100 frozen
Set-A episodes (seed 0).

    python benchmarks/table5.py [--frames 200000] [--epochs 5 10 20]
"""

from __future__ import annotations

import argparse

import torch
from _common import markdown_table, write_result

from diffhead.bench import evaluate
from diffhead.bench.paper import TABLE_VI
from diffhead.train import TrainConfig, train
from diffhead.train.presets import preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--epochs", type=int, nargs=3, default=[5, 10, 20])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--arms", nargs="+", help="train/evaluate only these arms")
    ap.add_argument("--out", default="runs/table5")
    args = ap.parse_args()
    torch.set_num_threads(1)
    base: TrainConfig = preset("diffusionvs").replace(frames=args.frames, eval_every=args.frames)
    arms = {"online": base}
    arms.update({f"static-{e}": base.replace(static=True, epochs=e) for e in args.epochs})
    results, rows = {}, []
    for name, cfg in arms.items():
        if args.arms and name not in args.arms:
            continue
        policy = train(cfg, f"{args.out}/{name}", progress=True)
        r = evaluate(policy, "A", trials=args.trials, seed=0, progress=False).summary()
        results[name] = {"config": cfg.to_dict(), "updates": cfg.total_updates, **r}
        rows.append(
            [
                name,
                args.frames,
                cfg.total_updates,
                f"{100 * r['sr']:.0f}",
                f"{100 * r['sr_paper']:.0f}",
                f"{100 * (r['te_mean'] or float('nan')):.3f}",
                f"{r['re_mean'] or float('nan'):.3f}",
                r["feature_losses"],
            ]
        )
        print(name, results[name])
    table = markdown_table(
        [
            "arm",
            "frames",
            "updates",
            "SR % (1cm/1deg)",
            "SR % (5cm/3deg)",
            "TE cm",
            "RE deg",
            "feature losses",
        ],
        rows,
    )
    print(table)
    write_result(
        "table5",
        {
            "set": "A",
            "seed": 0,
            "frames": args.frames,
            "paper (SR %, TE cm, RE deg; 2.4M frames, 5cm/3deg)": {
                arm: [row["sr"], row["te_cm"], row["re_deg"]] for arm, row in TABLE_VI.items()
            },
            "results": results,
            "markdown": table,
        },
    )


if __name__ == "__main__":
    main()
