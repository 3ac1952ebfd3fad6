"""Robustness: SR of DiffusionVS and the regression baseline at pixel noise 0, 0.5, 1, 2 px
(100 frozen Set-A episodes, seed 0) and through the rendered pipeline (PyBullet images +
AprilTag detection, 20 episodes).

    python benchmarks/robustness.py        # -> benchmarks/results/robustness.json
"""

from __future__ import annotations

import argparse

import torch
from _common import markdown_table, write_result

from diffhead.adapters import ServoPolicy
from diffhead.bench import evaluate

NOISE_PX = (0.0, 0.5, 1.0, 2.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--names", nargs="+", default=["diffusionvs", "regression"])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--rendered", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results, rows = {}, []
    for name in args.names:
        results[name] = {}
        for noise in NOISE_PX:
            r = evaluate(ServoPolicy.load(name), "A", trials=args.trials, seed=0,
                         pixel_noise=noise, progress=False).summary()  # fmt: skip
            results[name][f"noise_{noise}"] = r
            rows.append([name, f"{noise} px (analytic)", args.trials, f"{100 * r['sr']:.0f}",
                         f"{100 * r['sr_paper']:.0f}", r["feature_losses"],
                         f"{r['smoothness']:.4f}"])  # fmt: skip
            print(name, noise, r)
        if args.rendered:
            r = evaluate(ServoPolicy.load(name), "A", trials=args.rendered, seed=0,
                         render=True).summary()  # fmt: skip
            results[name]["rendered"] = r
            rows.append([name, "rendered + detected", args.rendered, f"{100 * r['sr']:.0f}",
                         f"{100 * r['sr_paper']:.0f}", r["feature_losses"],
                         f"{r['smoothness']:.4f}"])  # fmt: skip
            print(name, "rendered", r)
    table = markdown_table(["policy", "observations", "episodes", "SR % (1cm/1deg)",
                            "SR % (5cm/3deg)", "feature losses", "smoothness"], rows)
    print(table)
    write_result("robustness", {"set": "A", "seed": 0, "results": results, "markdown": table})


if __name__ == "__main__":
    main()
