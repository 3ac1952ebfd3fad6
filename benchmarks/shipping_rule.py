"""A shipping rule: does a candidate checkpoint beat a reference on every named set?

Both run the same frozen episodes of the validation seed (1, never the tables' seed 0) under
the same observation model; the candidate passes when its success rate (TE < 1 cm, RE < 1 deg)
is above the reference's on every set (with --at-least: not below it, for a candidate that is
meant to match the reference at a lower cost). Either may be a `noise.py` row such as
`<checkpoint>@steps=8`. Each set is one `noise.py` cell, so the failure causes
of both are kept and a decision can be read back. The rules themselves are fixed in
`diffhead/train/presets.py` before the candidate is evaluated on seed 0.

    .venv/bin/python benchmarks/shipping_rule.py runs/v03/diffusionvs-pnp-abc/policy \\
        --against diffusionvs-abc --sets B C --name rule_diffusionvs-pnp-abc
        # -> results/rules/rule_diffusionvs-pnp-abc.json
"""

from __future__ import annotations

import argparse

import torch
from _common import RESULTS, write_result
from noise import cell


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("candidate", help="checkpoint path or shipped name")
    ap.add_argument("--against", required=True, help="the reference checkpoint")
    ap.add_argument("--sets", nargs="+", default=["B", "C"])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1, help="a validation seed, never 0")
    ap.add_argument("--observation", default="detector")
    ap.add_argument("--at-least", action="store_true", help="pass on ties too")
    ap.add_argument("--name", required=True)
    args = ap.parse_args()
    if args.seed == 0:
        raise SystemExit("seed 0 is the evaluation seed: a shipping rule runs on validation seeds")
    torch.set_num_threads(1)
    results = {
        who: {s: cell(ckpt, s, args.observation, args.trials, args.seed) for s in args.sets}
        for who, ckpt in (("candidate", args.candidate), ("reference", args.against))
    }
    beats = (lambda c, r: c >= r) if args.at_least else (lambda c, r: c > r)
    passed = all(
        beats(results["candidate"][s]["sr"], results["reference"][s]["sr"]) for s in args.sets
    )
    for s in args.sets:
        print(
            f"{s}: candidate {100 * results['candidate'][s]['sr']:.0f} %, "
            f"reference {100 * results['reference'][s]['sr']:.0f} %"
        )
    print("PASSED" if passed else "FAILED")
    write_result(
        args.name,
        {
            "config": {
                "candidate": args.candidate,
                "against": args.against,
                "sets": args.sets,
                "trials": args.trials,
                "seed": args.seed,
                "observation": args.observation,
                "criterion": "TE < 1 cm and RE < 1 deg, candidate "
                + ("at least the reference" if args.at_least else "above reference")
                + " on every set",
            },
            "passed": passed,
            "results": results,
        },
        out=RESULTS / "rules" / f"{args.name}.json",
    )


if __name__ == "__main__":
    main()
