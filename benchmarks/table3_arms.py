"""Table III with two more arms, each trained exactly as a shipped arm but for one change:

* `graph-mip`: the shipped GraphDiffVS's config with `objective="mip"` (the Minimal Iterative
  Policy of "Much Ado About Noising", ICLR 2026: two steps of iterative regression with
  injected noise): diffusion against the strongest regression baseline, same encoder, budget,
  teacher and CNS-encoder start.
* `graphvs-cns`: the shipped GraphVS's config trained on CNS's augmentation (`observation=
  "cns"`: uniform jitter and a share of outlier corners each frame, `CNSAugmentation`): the
  paper's GraphVS was trained CNS's way and its GraphDiffVS without it, so this arm tests
  whether the paper's Table III gap comes from the training rather than the head. CNS itself
  trains online with the network driving (10 % of the envs follow the teacher) and truncated
  BPTT of 8 steps (hhcaz/CNS, `train_gvs_short_seq.py`), which is what the sequence trainer
  already does; its augmentation is the difference.

    .venv/bin/python benchmarks/table3_arms.py train --arm graph-mip   # -> runs/table3/<arm>
    .venv/bin/python benchmarks/table3_arms.py compare  # -> benchmarks/results/table3_arms.json

`compare` is `diffhead compare`'s protocol (`diffhead.bench.compare`: frozen episodes of Sets
A, B, C, 100 each, seed 0, exact corners, TE < 1 cm and RE < 1 deg) on the shipped pair and
every trained arm, in one run.
"""

from __future__ import annotations

import argparse
import dataclasses

from _common import CNS_WEIGHTS, ROOT, write_result

RUNS = ROOT / "runs" / "table3"
ARMS = {
    "graph-mip": ("graphdiffvs", {"objective": "mip"}),
    "graphvs-cns": ("graphvs", {"observation": "cns"}),
}
"""arm -> (the shipped arm whose training config it takes, the one change)."""


def config(arm: str):
    """The SequenceConfig of `arm`: its shipped arm's, with the one change."""
    from diffhead.adapters import ServoPolicy
    from diffhead.train.sequence import SequenceConfig

    base, change = ARMS[arm]
    shipped = ServoPolicy.load(base).meta["train"]
    cfg = SequenceConfig.from_dict({**shipped, "init_weights": str(CNS_WEIGHTS)})
    return dataclasses.replace(cfg, **change)


def _train(args: argparse.Namespace) -> None:
    import torch

    from diffhead.train import train

    torch.set_num_threads(args.threads)
    train(config(args.arm), out=RUNS / args.arm)


def _compare(args: argparse.Namespace) -> None:
    import torch

    from diffhead.adapters import ServoPolicy
    from diffhead.bench.compare import compare, format_table

    torch.set_num_threads(args.threads)
    sources = {"graphvs": "graphvs", "graphdiffvs": "graphdiffvs"}
    sources.update({a: RUNS / a / "policy" for a in ARMS if (RUNS / a / "policy.json").is_file()})
    policies = {name: ServoPolicy.load(src) for name, src in sources.items()}
    result = compare(policies, ["A", "B", "C"], trials=args.trials, seed=0)
    print(format_table(result))
    write_result(
        "table3_arms",
        {
            **result,
            "checkpoints": {k: str(v) for k, v in sources.items()},
            "configs": {a: config(a).to_dict() for a in sources if a in ARMS},
        },
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="step", required=True)
    t = sub.add_parser("train", help="train one arm (resumes)")
    t.add_argument("--arm", choices=sorted(ARMS), required=True)
    t.set_defaults(fn=_train)
    c = sub.add_parser("compare", help="Table III with the shipped pair and the trained arms")
    c.add_argument("--trials", type=int, default=100)
    c.set_defaults(fn=_compare)
    for p in (t, c):
        p.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
