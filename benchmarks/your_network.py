"""Your network, retrofitted: three networks diffhead does not ship, each trained as its user
wrote it (regression) and retrofitted with a diffusion head, through the same public calls.

    python benchmarks/your_network.py train --net corner-mlp --arm retrofitted --seed 11
    python benchmarks/your_network.py train --net attention --arm regression --seed 11 --seconds 600
    python benchmarks/your_network.py cost            # update cost, retrofitted / regression
    python benchmarks/your_network.py table           # -> benchmarks/results/your_network.json

`train` runs `train(ServoPolicy.from_net(net), TrainConfig(...), out=...)` on Set A under the
`detector` observation model, then evaluates on the 100 held-out episodes of seed 0 (success
TE < 1 cm and RE < 1 deg) and writes `report.json` into the run folder
(`runs/your_network/<net>-<arm>-s<seed>[-<seconds>s]`, resumable). Arms (`ARMS`): the net as
its user wrote it (regression), `retrofit(net)` (flow) and `retrofit(net, objective="mip")`.
Equal budget: the arms of a seed get the same frames and so the same updates (`--frames`).
Equal wall-clock (`--seconds S`): the frames each arm collects in S seconds at the fastest rate
its equal-budget runs measured (`arm_rate`: their logs' final frames/s, on a shared machine),
with a full learning-rate schedule over them. Training seeds 11, 12, 13 (validation seed 1,
evaluation seed 0: never a training seed).
`table` gathers the run folders into the JSON, means and spreads per network and arm.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from _common import ROOT, write_result

sys.path.insert(0, str(ROOT / "examples"))

from retrofit_attention import CornerTransformer  # noqa: E402
from retrofit_cns_graphvs import PRIOR_M, CNSServoNet  # noqa: E402
from retrofit_corner_mlp import CornerMLP  # noqa: E402

from diffhead.adapters import ServoPolicy, retrofit  # noqa: E402
from diffhead.bench import evaluate  # noqa: E402
from diffhead.serialization import atomic_write_json  # noqa: E402
from diffhead.train import Learner, TrainConfig, train  # noqa: E402

NETWORKS = {
    "corner-mlp": (CornerMLP, {}),
    "attention": (CornerTransformer, {"inputs": {"goal": "desired"}}),
    "cns-graphvs": (CNSServoNet, {"twist_scale": [PRIOR_M] * 3 + [1.0] * 3, "can_act": "any"}),
}
"""name -> (the network class, its `from_net` arguments)."""
ARMS = ("regression", "retrofitted", "retrofitted-mip")
"""The user's net as written, `retrofit(net)` (flow, the default) and `retrofit(net,
objective="mip")` (the two-step iterative regression of Pan et al. 2026, issue 27's challenger
to the diffusion head)."""
OBJECTIVE = {"retrofitted": "flow", "retrofitted-mip": "mip"}
SEEDS = (11, 12, 13)
FRAMES = 500_000
OBSERVATION = "detector"
RUNS = ROOT / "runs" / "your_network"


def make_net(name: str, seed: int) -> torch.nn.Module:
    """The network `name`, its initial weights drawn from `seed` (the CNS net starts from the
    released weights when `_common.CNS_WEIGHTS` exists, else from random ones)."""
    from _common import CNS_WEIGHTS

    torch.manual_seed(seed)
    cls, _ = NETWORKS[name]
    if cls is CNSServoNet:
        return cls(str(CNS_WEIGHTS) if CNS_WEIGHTS.is_file() else None)
    return cls()


def policy_for(name: str, arm: str, seed: int) -> ServoPolicy:
    net = make_net(name, seed)
    if arm != "regression":
        net = retrofit(net, objective=OBJECTIVE[arm])
    return ServoPolicy.from_net(net, **NETWORKS[name][1])


def config(frames: int, seed: int) -> TrainConfig:
    return TrainConfig(
        frames=frames,
        sampling="A",
        observation=OBSERVATION,
        seed=seed,
        eval_trials=30,
        eval_every=100_000,
        checkpoint_every=50_000,
    )


def folder(name: str, arm: str, seed: int, seconds: int | None) -> Path:
    return RUNS / (f"{name}-{arm}-s{seed}" + (f"-{seconds}s" if seconds else ""))


def cmd_train(args: argparse.Namespace) -> None:
    frames = args.frames
    if args.seconds:
        rate = arm_rate(args.net, args.arm)
        frames = max(20_000, int(round(rate * args.seconds, -3)))
        print(f"{args.net} {args.arm}: {rate:.0f} frames/s -> {frames} frames in {args.seconds} s")
    out = folder(args.net, args.arm, args.seed, args.seconds)
    policy = policy_for(args.net, args.arm, args.seed)
    start = time.perf_counter()
    trained = train(policy, config(frames, args.seed), out=out, progress=not args.quiet)
    seconds = time.perf_counter() - start
    report = evaluate(trained, "A", trials=args.trials, seed=0, observation=OBSERVATION)
    print(report)
    record = {
        "net": args.net,
        "arm": args.arm,
        "seed": args.seed,
        "frames": frames,
        "updates": json.loads((out / "log.json").read_text())["rows"][-1]["updates"],
        "train_seconds_this_call": seconds,
        "wall_clock_budget_s": args.seconds,
        "report": report.summary(),
    }
    atomic_write_json(out / "report.json", record)


def arm_rate(name: str, arm: str) -> float:
    """The arm's frames per second: the fastest of its equal-budget runs' final rates (whole
    runs, collection, updates and validation included). The machine these ran on was shared,
    so the slowest runs measure the load; the fastest is the nearest to one free core."""
    rates = [
        json.loads(p.read_text())["rows"][-1]["frames_per_s"]
        for p in RUNS.glob(f"{name}-{arm}-s*/log.json")
        if not p.parent.name.endswith("s")  # equal-budget runs (a wall-clock one ends "600s")
        and (p.parent / "report.json").is_file()  # finished
    ]
    if not rates:
        raise SystemExit(f"no equal-budget run of {name} {arm} to read its rate from: train one")
    return max(rates)


def update_ms(policy: ServoPolicy, batch: dict, repeats: int = 15, steps: int = 20) -> float:
    """Median time of one Learner update (loss, backward, AdamW, EMA) on `batch`, ms."""
    learner = Learner(policy, total_updates=10_000)
    times = []
    for _ in range(repeats):
        learner.update(batch)
        t = time.perf_counter()
        for _ in range(steps):
            learner.update(batch)
        times.append((time.perf_counter() - t) / steps * 1e3)
    return statistics.median(times)


def cmd_cost(args: argparse.Namespace) -> None:
    """Per-update cost at batch 256, one thread, each arm of each network (arms interleaved
    so that a change in the machine's load hits both), with the decoders' parameter counts."""
    from diffhead.sim import ServoEnv
    from diffhead.train import Collector

    torch.set_num_threads(1)
    rows = {}
    for name in NETWORKS:
        policies = {
            arm: policy_for(name, arm, 0) for arm in ARMS
        }  # the frames come from the expert: the same batch for both arms
        frames = Collector(ServoEnv(256, "A", observation=OBSERVATION), None, seed=5).collect(1)
        batch = {  # as the replay buffer gives it: float32, `valid` bool
            k: torch.from_numpy(v).float() if v.dtype.kind == "f" else torch.from_numpy(v)
            for k, v in frames.items()
        }
        times = {arm: [] for arm in ARMS}
        for _ in range(args.rounds):
            for arm, policy in policies.items():
                times[arm].append(update_ms(policy, batch, repeats=3))
        med = {arm: statistics.median(t) for arm, t in times.items()}
        rows[name] = {
            "update_ms": med,
            "ratio": med["retrofitted"] / med["regression"],
            "ratio_mip": med["retrofitted-mip"] / med["regression"],
            "decoder_parameters": {
                arm: sum(p.numel() for p in p_.decoder.parameters()) for arm, p_ in policies.items()
            },
            "head": policies["retrofitted"].decoder.head.config.to_dict(),
            "head_mip": policies["retrofitted-mip"].decoder.head.config.to_dict(),
        }
        print(f"{name}: {med} ms, ratio {rows[name]['ratio']:.2f}")
    write_result("your_network_cost", {"batch": 256, "threads": 1, "networks": rows})


def _spread(values: list[float]) -> dict:
    return {
        "mean": statistics.mean(values),
        "min": min(values),
        "max": max(values),
        "per_seed": values,
    }


def cmd_table(args: argparse.Namespace) -> None:
    records = [json.loads(p.read_text()) for p in sorted(RUNS.glob("*/report.json"))]
    table: dict = {}
    for budget in ("equal_updates", "equal_wall_clock"):
        for name in NETWORKS:
            for arm in ARMS:
                rs = [
                    r
                    for r in records
                    if r["net"] == name
                    and r["arm"] == arm
                    and bool(r["wall_clock_budget_s"]) == (budget == "equal_wall_clock")
                ]
                if not rs:
                    continue
                rs.sort(key=lambda r: r["seed"])
                table.setdefault(budget, {}).setdefault(name, {})[arm] = {
                    "seeds": [r["seed"] for r in rs],
                    "frames": [r["frames"] for r in rs],
                    "updates": [r["updates"] for r in rs],
                    "sr": _spread([r["report"]["sr"] for r in rs]),
                    "sr_paper": _spread([r["report"]["sr_paper"] for r in rs]),
                    "feature_losses": [r["report"]["feature_losses"] for r in rs],
                    "te_mean_mm": [1e3 * r["report"]["te_mean"] for r in rs if r["report"]["sr"]],
                }
    payload = {
        "observation": OBSERVATION,
        "episodes": "Set A, 100, seed 0",
        "criterion": "TE < 1 cm and RE < 1 deg (sr); TE < 5 cm and RE < 3 deg (sr_paper)",
        "table": table,
    }
    write_result("your_network", payload)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="verb", required=True)
    t = sub.add_parser("train", help="train and evaluate one network, arm and seed")
    t.add_argument("--net", choices=list(NETWORKS), required=True)
    t.add_argument("--arm", choices=ARMS, required=True)
    t.add_argument("--seed", type=int, required=True)
    t.add_argument("--frames", type=int, default=FRAMES)
    t.add_argument("--seconds", type=int, help="equal wall-clock budget instead of --frames")
    t.add_argument("--trials", type=int, default=100)
    t.add_argument("--quiet", action="store_true")
    c = sub.add_parser("cost", help="update cost of each arm")
    c.add_argument("--rounds", type=int, default=5)
    sub.add_parser("table", help="gather the run folders into benchmarks/results")
    args = ap.parse_args()
    torch.set_num_threads(1)
    {"train": cmd_train, "cost": cmd_cost, "table": cmd_table}[args.verb](args)


if __name__ == "__main__":
    main()
