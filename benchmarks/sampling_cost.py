"""Sampling cost vs quality: SR on 100 frozen Set-A episodes and act() latency at batch 1,
one thread, for flow with 1, 2, 4, 10 Euler steps (the shipped `diffusionvs`, which replans
every step, on `detector` observations; the 0.1 `diffusionvs-exact`, 4 actions per plan, on
exact corners), the shortcut head `diffusionvs-shortcut` with 1, 2, 8 steps (`detector`), the
B / C policy `diffusionvs-shortcut-pnp-abc` with 1 and 8 draws averaged per plan
(`DiffusionDecoder.samples`, `detector`) and
DDIM 10 / DDPM 100 (`diffusionvs-ddpm`, exact corners). Latency is
reported both for an act() call that samples a new chunk and as the mean per control step (a
chunk serves n_act steps).

    python benchmarks/sampling_cost.py     # -> benchmarks/results/sampling_cost.json
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _common import markdown_table, servo_views, write_result

from diffhead.adapters import ServoPolicy
from diffhead.bench import evaluate
from diffhead.sim import ServoEnv

SETTINGS = (
    [("diffusionvs", "detector", {"steps": s}) for s in (1, 2, 4, 10)]
    + [("diffusionvs-shortcut", "detector", {"steps": s}) for s in (1, 2, 8)]
    + [("diffusionvs-shortcut-pnp-abc", "detector", {"samples": k}) for k in (1, 8)]
    + [("diffusionvs-exact", "exact", {"steps": s}) for s in (1, 2, 4, 10)]
    + [
        ("diffusionvs-ddpm", "exact", {"sampler": "ddim", "steps": 10}),
        ("diffusionvs-ddpm", "exact", {"sampler": "ddpm"}),
    ]
)


def latency(policy: ServoPolicy, calls: int = 400) -> tuple[float, float]:
    """(ms of an act() call that samples a chunk, mean ms per act() call) at batch 1."""
    env = ServoEnv(1, "A", seed=3)
    views = servo_views(env.reset(seed=3))
    policy.reset()
    sampling, every = [], []
    for i in range(calls):
        obs = views[i % len(views)]
        t = time.perf_counter()
        policy.act(obs)
        dt = time.perf_counter() - t
        every.append(dt)
        if i % policy.n_act == 0:
            sampling.append(dt)
    warm = len(sampling) // 10
    return 1e3 * float(np.median(sampling[warm:])), 1e3 * float(np.mean(every[calls // 10 :]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--trials", type=int, default=100)
    args = ap.parse_args()
    torch.set_num_threads(1)
    results, rows = [], []
    for name, observation, sampling in SETTINGS:
        policy = ServoPolicy.load(name)
        overrides = dict(sampling)
        policy.decoder.samples = overrides.pop("samples", 1)
        policy.decoder.sampling = overrides
        r = evaluate(
            policy, "A", trials=args.trials, seed=0, observation=observation, progress=False
        ).summary()
        sample_ms, step_ms = latency(policy)
        label = f"{name} {observation} {sampling}"
        results.append(
            {
                "checkpoint": name,
                "observation": observation,
                "sampling": sampling,
                "n_act": policy.n_act,
                "sampling_act_ms": sample_ms,
                "mean_step_ms": step_ms,
                **r,
            }
        )
        rows.append([label, f"{100 * r['sr']:.0f}", f"{sample_ms:.3f}", f"{step_ms:.3f}"])
        print(label, results[-1])
    table = markdown_table(
        ["setting", "SR % (1cm/1deg)", "sampling act() ms", "mean ms per step"], rows
    )
    print(table)
    write_result(
        "sampling_cost",
        {"set": "A", "seed": 0, "trials": args.trials, "results": results, "markdown": table},
    )


if __name__ == "__main__":
    main()
