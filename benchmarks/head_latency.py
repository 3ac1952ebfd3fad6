"""Head latency on one CPU thread: sample() per sampler, the bare denoiser call, a training step.

Writes benchmarks/results/head_latency.json. Config: cond 16, width 256, depth 3, horizon 8,
action 8 (the servo head). Sampler overhead = sample time / (steps * bare denoiser call), both
measured in this run (target <= 1.30). Medians over many repetitions.

    python benchmarks/head_latency.py [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from _common import RESULTS, median_ms, write_result

from diffhead import DiffusionHead, RegressionHead

COND, WIDTH, DEPTH, HORIZON, ACTION = 16, 256, 3, 8, 8
SAMPLERS = [  # (label, objective, sample kwargs, steps)
    ("flow-1", "flow", {"steps": 1}, 1),
    ("flow-2", "flow", {"steps": 2}, 2),
    ("flow-4", "flow", {"steps": 4}, 4),
    ("flow-10", "flow", {"steps": 10}, 10),
    ("ddim-10", "ddpm", {"steps": 10}, 10),
    ("ddpm-100", "ddpm", {"sampler": "ddpm"}, 100),
]


def paired_median_ms(fn, bare, steps: int, reps: int) -> tuple[float, float]:
    """Medians of fn() and of one bare() call, interleaved so both see the same machine load."""
    for _ in range(3):
        fn(), bare()
    t_fn, t_bare = [], []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        t_fn.append(time.perf_counter() - t)
        for _ in range(min(steps, 10)):
            t = time.perf_counter()
            bare()
            t_bare.append(time.perf_counter() - t)
    return 1e3 * statistics.median(t_fn), 1e3 * statistics.median(t_bare)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--out", default=str(RESULTS / "head_latency.json"))
    args = parser.parse_args()
    scale = 0.2 if args.quick else 1.0
    torch.set_num_threads(1)
    torch.manual_seed(0)
    heads = {
        obj: DiffusionHead(COND, ACTION, HORIZON, objective=obj, width=WIDTH, depth=DEPTH).eval()
        for obj in ("flow", "ddpm")
    }
    rows = []
    for batch in (1, 256):
        cond = torch.randn(batch, COND)
        a, t = torch.randn(batch, HORIZON * ACTION), torch.rand(batch)
        for label, obj, kwargs, steps in SAMPLERS:
            head = heads[obj]
            den = head.denoiser

            @torch.no_grad()
            def bare(den=den, a=a, t=t, cond=cond):
                return den(a, t, cond)

            reps = max(10, int((3000 if batch == 1 else 100) * scale / steps))
            ms, bare_ms = paired_median_ms(
                lambda head=head, cond=cond, kwargs=kwargs: head.sample(cond, **kwargs),
                bare,
                steps,
                reps,
            )
            rows.append(
                {
                    "sampler": label,
                    "batch": batch,
                    "steps": steps,
                    "sample_ms": round(ms, 4),
                    "bare_denoiser_ms": round(bare_ms, 4),
                    "overhead": round(ms / (steps * bare_ms), 3),
                }
            )
            print(
                f"batch {batch:>3} {label:<9} {ms:8.3f} ms  bare {bare_ms:.3f} ms  "
                f"overhead {ms / (steps * bare_ms):.2f}"
            )
    train = {}
    g = torch.Generator().manual_seed(0)
    cond, action = torch.randn(256, COND, generator=g), torch.rand(256, HORIZON, ACTION) * 2 - 1
    train_heads = {
        **heads,
        "regression": RegressionHead(COND, ACTION, HORIZON, width=WIDTH, depth=DEPTH),
    }
    for name, head in train_heads.items():
        head.train()
        opt = torch.optim.AdamW(head.parameters(), lr=1e-4)

        def step(head=head, opt=opt):
            opt.zero_grad(set_to_none=True)
            head.loss(cond, action, generator=g).backward()
            opt.step()

        train[name] = round(median_ms(step, max(10, int(100 * scale))), 3)
        print(f"train step batch 256 {name:<10} {train[name]:8.3f} ms")
    result = {
        "description": __doc__.splitlines()[0],
        "config": {
            "cond_dim": COND,
            "width": WIDTH,
            "depth": DEPTH,
            "horizon": HORIZON,
            "action_dim": ACTION,
            "threads": 1,
        },
        "sample": rows,
        "train_step_ms_batch256_adamw": train,
        "quick": args.quick,
    }
    write_result("head_latency", result, out=args.out)


if __name__ == "__main__":
    main()
