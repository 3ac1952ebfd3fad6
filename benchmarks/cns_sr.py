"""Success rate of the official CNS weights in our world (Sets A, B, C; the 2x2 tag board).

The released CNS GraphVS (`GraphVS.from_cns_state_dict`) as a ServoPolicy (GRU memory carried,
linear part times the distance prior d), run by `evaluate` on the tables' frozen episodes
(seed 0, `--trials` per set) over `BOARD_PRESETS["grid2x2"]` (16 corners), dt = 0.05 s,
200 steps. Merged into benchmarks/results/cns_oracle.json under "sr_our_world" (the other keys,
from cns_oracle.py, are kept).

    .venv/bin/python benchmarks/cns_sr.py
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from _common import CNS_WEIGHTS, RESULTS, write_result

from diffhead.adapters import graphvs_policy
from diffhead.backbones.graphvs import GraphVS
from diffhead.bench import evaluate
from diffhead.sim import BOARD_PRESETS


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", type=Path, default=CNS_WEIGHTS)
    ap.add_argument("--sets", nargs="+", default=["A", "B", "C"])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS / "cns_oracle.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    net = GraphVS.from_cns_state_dict(args.weights).eval()
    policy = graphvs_policy(net, board=BOARD_PRESETS["grid2x2"].to_dict())
    t0 = time.perf_counter()
    per_set = {}
    for s in args.sets:
        report = evaluate(policy, s, trials=args.trials, seed=args.seed, progress=False)
        per_set[s] = report.summary()
        print(
            f"Set {s}: SR {100 * report.sr:.0f}% (TE < 1 cm, RE < 1 deg), paper criterion "
            f"{100 * report.sr_paper:.0f}%, feature losses {report.feature_losses}, "
            f"median final TE {100 * sorted(report.te)[len(report.te) // 2]:.1f} cm"
        )
    sr_our_world = {
        "policy": "GraphVS.from_cns_state_dict as a ServoPolicy (horizon 1, memory carried)",
        "board": BOARD_PRESETS["grid2x2"].to_dict(),
        "trials": args.trials,
        "seed": args.seed,
        "criterion": "primary TE < 1 cm and RE < 1 deg (sr); sr_paper 5 cm / 3 deg",
        "sets": per_set,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    write_result("cns_sr", sr_our_world, out=args.out, key="sr_our_world")


if __name__ == "__main__":
    main()
