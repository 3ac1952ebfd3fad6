"""act() latency of the shipped policies on every inference path, side by side, one thread.

Paths: "eager" (ServoPolicy.act), "compiled" (`policy.compile(B)`: the corner encoder, the
unrolled sampler and the codec traced and frozen as one graph; a graph policy's recurrent
encoder stays eager in front of its traced sample-and-decode), "onnx" (`export_onnx` +
`OnnxPolicy` in onnxruntime; corner-encoder policies only) and, with --aoti, "aoti"
(`policy.compile(1, backend="aoti")`, tens of seconds per compile) for the policies in
AOTI_POLICIES at batch 1.
Each timed call is an act() that plans a new chunk (see `planning_act_s`), at batch 1 and 256,
on fixed Set-A observations (a few that take turns, so that no call repeats the view of the
calls just before it, as in a servo loop); medians over `--reps` calls, timed in `--rounds`
rounds that visit every policy and path in turn (`interleaved_act_ms`). Ratios to the
regression policy of the same family (corner: `regression`; graph: `graphvs`) are taken on the
same path in this run.
A row may be a `noise.py` row name (`diffusionvs-shortcut-pnp-abc@samples=8`: 8 draws averaged;
`@visibility` last: every path's act() behind `control.VisibilityFilter`, whose PnP on the
current view and projection are timed with it).
One-off costs (compile, export) are reported separately.

    python benchmarks/inference_latency.py [--reps 300]   # -> results/inference_latency.json
    python benchmarks/inference_latency.py --aoti --name inference_latency_aoti
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import markdown_table, servo_views, write_result
from noise import make_policy

from diffhead.adapters.deploy import OnnxPolicy
from diffhead.control import VisibilityFilter
from diffhead.sim import ServoEnv
from diffhead.sim.board import as_board

POLICIES = {  # name: the regression policy it is compared with
    "regression": "regression",
    "diffusionvs": "regression",
    "diffusionvs-ddpm": "regression",
    "diffusionvs-shortcut": "regression",
    "diffusionvs-shortcut-pnp-abc": "regression",
    "diffusionvs-shortcut-pnp-abc@samples=8": "regression",  # 8 draws averaged per plan
    "diffusionvs-shortcut-pnp-abc@samples=8@visibility": "regression",  # the 0.2 B / C setting
    # the B / C setting: the residual policy (its law added to the network's twist in numpy)
    "diffusionvs-shortcut-pnp-residual-abc@samples=8@visibility": "regression",
    "graphvs": "graphvs",
    "graphdiffvs": "graphvs",
}
BATCHES = (1, 256)
AOTI_POLICIES = ("regression", "diffusionvs-shortcut", "graphvs", "graphdiffvs")


def _servo_policy(policy):
    """The policy a `noise.py` row wraps in a `VisibilityFilter` (`@visibility`), else itself:
    the one that compiles, exports and has `n_act`."""
    return policy.policy if isinstance(policy, VisibilityFilter) else policy


def planning_act_s(policy, views, reps: int) -> list[float]:
    """Seconds of `reps` act() calls that plan, cycling through the observations `views`
    (`_common.servo_views`): with n_act > 1 every env's queue is expired before each
    call (untimed; a corner policy keeps no other state), with n_act = 1 (the recurrent graph
    policies) every call plans anyway and the memory carries on."""
    everyone = np.ones(views[0].batch_size, dtype=bool)
    n_act = _servo_policy(policy).n_act
    times = []
    for i in range(reps):
        if n_act > 1:
            policy.reset(everyone)
        obs = views[i % len(views)]
        t = time.perf_counter()
        policy.act(obs)
        times.append(time.perf_counter() - t)
    return times


def interleaved_act_ms(runners: dict, reps: int, rounds: int, warmup: int = 20) -> dict:
    """Median ms of a planning act() for each (policy, obs) in `runners`, timed in `rounds`
    rounds that visit every runner in turn: a slow spell of the machine then lands on every
    policy and path alike, so the ratios of one run compare like with like."""
    times = {key: [] for key in runners}
    for policy, views in runners.values():
        policy.reset()
        planning_act_s(policy, views, warmup)
    per_round = max(1, reps // rounds)
    for _ in range(rounds):
        for key, (policy, views) in runners.items():
            times[key] += planning_act_s(policy, views, per_round)
    return {key: 1e3 * statistics.median(t) for key, t in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=10, help="interleaved rounds per batch size")
    ap.add_argument("--aoti", action="store_true", help="also time the AOTInductor path")
    ap.add_argument("--name", default="inference_latency", help="result name (results/NAME.json)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    results, rows, one_off = [], [], {}
    tmp = Path(tempfile.mkdtemp())
    for b in BATCHES:
        runners = {}
        for name in POLICIES:
            eager = make_policy(name)
            obs = servo_views(ServoEnv(b, "A", board=as_board(eager.board), seed=3).reset())
            runners[(name, "eager")] = (eager, obs)
            compiled = make_policy(name)
            t = time.perf_counter()
            _servo_policy(compiled).compile(b)
            one_off[f"{name}/compile/{b}"] = time.perf_counter() - t
            runners[(name, "compiled")] = (compiled, obs)
            if args.aoti and b == 1 and name in AOTI_POLICIES:
                aoti = make_policy(name)
                t = time.perf_counter()
                backend = _servo_policy(aoti).compile(b, backend="aoti").compiled.backend
                one_off[f"{name}/compile-{backend}/{b}"] = time.perf_counter() - t
                path = backend if backend == "aoti" else "aoti-fell-back-to-jit"
                runners[(name, path)] = (aoti, obs)
            torch_policy = _servo_policy(eager)
            if torch_policy.encoder.config()["type"] == "corners":
                t = time.perf_counter()
                path = torch_policy.export_onnx(tmp / f"{len(runners)}.onnx")
                onnx_policy = OnnxPolicy(path, threads=1)
                one_off[f"{name}/export/{b}"] = time.perf_counter() - t
                if isinstance(eager, VisibilityFilter):  # the same filter behind the export
                    onnx_policy = VisibilityFilter(onnx_policy)
                runners[(name, "onnx")] = (onnx_policy, obs)
        reps = args.reps if b == 1 else max(20, args.reps // 10)
        for (name, path), ms in interleaved_act_ms(runners, reps, args.rounds).items():
            results.append({"policy": name, "batch": b, "path": path, "act_ms": ms})
            print(results[-1], flush=True)
    by = {(r["policy"], r["batch"], r["path"]): r["act_ms"] for r in results}
    for r in results:
        base = by[(POLICIES[r["policy"]], r["batch"], r["path"])]
        r["over_regression_same_path"] = r["act_ms"] / base
        rows.append(
            [
                r["policy"],
                r["batch"],
                r["path"],
                f"{r['act_ms']:.3f}",
                f"{r['over_regression_same_path']:.2f}",
            ]
        )
    table = markdown_table(["policy", "batch", "path", "planning act() ms", "x regression"], rows)
    print(table)
    write_result(
        args.name,
        {
            "reps_batch1": args.reps,
            "rounds": args.rounds,
            "aoti": args.aoti,
            "results": results,
            "one_off_s": one_off,
            "markdown": table,
        },
    )


if __name__ == "__main__":
    main()
