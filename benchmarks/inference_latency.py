"""act() latency of the shipped policies on every inference path, side by side, one thread.

Paths: "eager" (ServoPolicy.act), "compiled" (`policy.compile(B)`: the sample-and-decode traced
and frozen), "onnx" (`export_onnx` + `OnnxPolicy` in onnxruntime; corner-encoder policies only)
and, with --aoti, "aoti" (`policy.compile(1, backend="aoti")`, minutes per compile) for the
policies in AOTI_POLICIES at batch 1.
Each timed call is an act() that plans a new chunk (see `planning_act_ms`), at batch 1 and 256,
on fixed Set-A observations; medians over `--reps` calls. Ratios to
the regression policy of the same family (corner: `regression`; graph: `graphvs`) are taken on
the same path in this run. One-off costs (compile, export) are reported separately.

    python benchmarks/inference_latency.py [--reps 300]   # -> results/inference_latency.json
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _common import markdown_table, write_result

from diffhead.adapters import ServoPolicy
from diffhead.adapters.deploy import OnnxPolicy
from diffhead.sim import ServoEnv
from diffhead.sim.board import as_board

POLICIES = {  # name: the regression policy it is compared with
    "regression": "regression",
    "diffusionvs": "regression",
    "diffusionvs-ddpm": "regression",
    "diffusionvs-shortcut": "regression",
    "graphvs": "graphvs",
    "graphdiffvs": "graphvs",
}
BATCHES = (1, 256)
AOTI_POLICIES = ("regression", "diffusionvs")


def planning_act_ms(policy, obs, reps: int, warmup: int = 20) -> float:
    """Median ms of an act() call that plans: with n_act > 1 every env's queue is expired
    before the call (untimed; a corner policy keeps no other state), with n_act = 1 (the
    recurrent graph policies) every call plans anyway and the memory carries on."""
    everyone = np.ones(obs.batch_size, dtype=bool)
    policy.reset()
    times = []
    for i in range(warmup + reps):
        if i and policy.n_act > 1:
            policy.reset(everyone)
        t = time.perf_counter()
        policy.act(obs)
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times[warmup:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--aoti", action="store_true", help="also time the AOTInductor path")
    args = ap.parse_args()
    torch.set_num_threads(1)
    results, rows, one_off = [], [], {}
    tmp = Path(tempfile.mkdtemp())
    for b in BATCHES:
        for name in POLICIES:
            policy = ServoPolicy.load(name)
            obs = ServoEnv(b, "A", board=as_board(policy.board), seed=3).reset()
            reps = args.reps if b == 1 else max(20, args.reps // 10)
            paths = {"eager": planning_act_ms(policy, obs, reps)}
            t = time.perf_counter()
            policy.compile(b)
            one_off[f"{name}/compile/{b}"] = time.perf_counter() - t
            paths["compiled"] = planning_act_ms(policy, obs, reps)
            if args.aoti and b == 1 and name in AOTI_POLICIES:
                t = time.perf_counter()
                policy.compile(b, backend="aoti")
                one_off[f"{name}/compile-{policy.compiled.backend}/{b}"] = time.perf_counter() - t
                paths[
                    policy.compiled.backend
                    if policy.compiled.backend == "aoti"
                    else "aoti-fell-back-to-jit"
                ] = planning_act_ms(policy, obs, reps)
            policy.compile(None)
            if policy.encoder.config()["type"] == "corners":
                t = time.perf_counter()
                onnx_policy = OnnxPolicy(policy.export_onnx(tmp / f"{name}.onnx"), threads=1)
                one_off[f"{name}/export/{b}"] = time.perf_counter() - t
                paths["onnx"] = planning_act_ms(onnx_policy, obs, reps)
            for path, ms in paths.items():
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
        "inference_latency",
        {
            "reps_batch1": args.reps,
            "aoti": args.aoti,
            "results": results,
            "one_off_s": one_off,
            "markdown": table,
        },
    )


if __name__ == "__main__":
    main()
