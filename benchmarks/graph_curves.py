"""Validation SR against training frames for the GraphVS / GraphDiffVS runs (Table III).

Reads the training logs in benchmarks/results/train/ (one per run: `<name>.json`, the log.json
the sequence trainer wrote) and plots, per sampling set, the validation SR of the EMA policy
(`eval_seed` 1, 30 episodes per set and point) for each run. Nothing is trained or evaluated.

    .venv/bin/python benchmarks/graph_curves.py            # -> results/graph_curves.png
    .venv/bin/python benchmarks/graph_curves.py --runs graphvs-hybrid graphdiffvs-hybrid \\
        --out benchmarks/results/graph_curves_hybrid.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

TRAIN_LOGS = Path(__file__).resolve().parent / "results" / "train"
SETS = ("A", "B", "C")


def curves(name: str) -> dict[str, tuple[list[int], list[float]]]:
    """{set: (frames, validation SR in %)} from the log of run `name`."""
    rows = json.loads((TRAIN_LOGS / f"{name}.json").read_text())["rows"]
    out = {}
    for s in SETS:
        points = [(r["frames"], 100 * r[f"val_sr_{s}"]) for r in rows if f"val_sr_{s}" in r]
        if points:
            out[s] = ([f for f, _ in points], [v for _, v in points])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", default=["graphvs", "graphdiffvs"])
    ap.add_argument("--out", type=Path, default=TRAIN_LOGS.parent / "graph_curves.png")
    args = ap.parse_args()
    fig, axes = plt.subplots(1, len(SETS), figsize=(4 * len(SETS), 3.2), sharey=True)
    for name in args.runs:
        for ax, s in zip(axes, SETS, strict=True):
            frames, sr = curves(name).get(s, ([], []))
            ax.plot([f / 1e3 for f in frames], sr, marker="o", label=name)
    for ax, s in zip(axes, SETS, strict=True):
        ax.set_title(f"Set {s}")
        ax.set_xlabel("training frames (k)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("validation SR (%), seed 1")
    axes[0].set_ylim(0, 102)
    axes[-1].legend(loc="lower right")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
