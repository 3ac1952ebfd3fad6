"""Few-step sampling on a conditional bimodal target: does the head keep both modes?

Task (issue 11): condition c ~ U[-1, 1], target a = 0.5 c +- 0.4 (fair coin), 1-D, horizon 1;
head width 64, depth 2, Adam 3e-3 decayed to 0 on a cosine over the run (without the decay the
last noisy updates leave the transition between the modes blurred), batch 256. Each arm is
trained from the same seeds and sampled at the steps it is meant for: plain flow matching at 4
(its default) and 20 Euler steps, the shortcut objective (the default of a new head, with its
default clean-action prediction, and with velocity prediction) at 1, 2 and 4 steps. With
r = a - 0.5 c, a sample is in the + mode if |r - 0.4| <= NEAR, in the - mode if
|r + 0.4| <= NEAR and between them if |r| < 0.4 - NEAR (the central half of the gap).
Target for a new head's default sampler: each mode 45-55 %, <= 3 % between.
Also times a training step (batch 256, one thread) of each objective at this size and at the
servo head's size (cond 33, width 256, depth 3, horizon 8, action 8).

    python benchmarks/bimodal.py [--iters 3000,20000] [--seeds 2] [--jobs 2]
                                                     # -> results/bimodal.json

Settings of the objective were chosen on other seeds (`--first-seed 101 --arms shortcut
--no-write`); the reported run uses seeds 0, 1.
"""

from __future__ import annotations

import argparse
import math
from concurrent.futures import ProcessPoolExecutor

import torch
from _common import markdown_table, median_ms, write_result

from diffhead import DiffusionHead

LR = 3e-3
NEAR = 0.2  # half-width of a mode's window (the modes are 0.8 apart)
ARMS = {  # label: (objective, head kwargs, sampling steps)
    "flow": ("flow", {}, (4, 20)),
    "shortcut": ("shortcut", {}, (1, 2, 4)),
    "shortcut-velocity": ("shortcut", {"prediction": "velocity"}, (1, 2, 4)),
}


def batch(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(cond (n, 1) ~ U[-1, 1], action (n, 1, 1) = 0.5 c +- 0.4)."""
    c = torch.rand(n, 1, generator=gen) * 2 - 1
    sign = torch.randint(0, 2, (n, 1), generator=gen) * 2.0 - 1.0
    return c, (0.5 * c + 0.4 * sign).unsqueeze(-1)


def fractions(cond: torch.Tensor, sample: torch.Tensor) -> dict[str, float]:
    """Share of samples in the + mode, the - mode, between them, and outside both."""
    r = sample.reshape(-1) - 0.5 * cond.reshape(-1)
    plus, minus = (r - 0.4).abs() <= NEAR, (r + 0.4).abs() <= NEAR
    between = r.abs() < 0.4 - NEAR
    out = {"plus": plus, "minus": minus, "between": between, "outside": ~(plus | minus | between)}
    return {k: float(v.double().mean()) for k, v in out.items()}


def passes(f: dict[str, float]) -> bool:
    return 0.45 <= f["plus"] <= 0.55 and 0.45 <= f["minus"] <= 0.55 and f["between"] <= 0.03


def train(objective: str, kwargs: dict, evals: list[int], seed: int):
    """Train one head; yield (iterations, head in eval mode) at each count in `evals`.

    Adam at 3e-3, decayed to 0 on a cosine over max(evals) steps."""
    torch.manual_seed(seed)
    head = DiffusionHead(1, 1, 1, objective=objective, width=64, depth=2, **kwargs)
    opt = torch.optim.Adam(head.parameters(), lr=LR)
    gen = torch.Generator().manual_seed(seed + 1000)
    total = max(evals)
    for it in range(1, total + 1):
        for group in opt.param_groups:
            group["lr"] = LR * 0.5 * (1 + math.cos(math.pi * (it - 1) / total))
        c, a = batch(256, gen)
        loss = head.loss(c, a, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if it in evals:
            yield it, head.eval()
            head.train()


def step_ms(
    objective: str, cond_dim: int, horizon: int, action_dim: int, width: int, depth: int
) -> float:
    """Median ms of one Adam training step at batch 256 for a freshly built head."""
    torch.manual_seed(0)
    head = DiffusionHead(
        cond_dim, action_dim, horizon, objective=objective, width=width, depth=depth
    )
    opt = torch.optim.Adam(head.parameters(), lr=1e-4)
    gen = torch.Generator().manual_seed(0)
    cond = torch.rand(256, cond_dim, generator=gen)
    action = torch.rand(256, horizon, action_dim, generator=gen) * 2 - 1

    def one() -> None:
        loss = head.loss(cond, action, generator=gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return median_ms(one, reps=200, warmup=20)


def run_arm(arm: str, seed: int, evals: list[int], samples: int) -> tuple[list, list]:
    """Train one arm from one seed and sample it: (result dicts, table rows)."""
    torch.set_num_threads(1)
    objective, kwargs, step_list = ARMS[arm]
    results, rows = [], []
    for iters, head in train(objective, kwargs, evals, seed):
        gen = torch.Generator().manual_seed(10_000 + seed)
        cond = torch.rand(samples, 1, generator=gen) * 2 - 1
        for steps in step_list:
            f = fractions(cond, head.sample(cond, steps=steps, generator=gen))
            results.append(
                {
                    "arm": arm,
                    "objective": objective,
                    **kwargs,
                    "seed": seed,
                    "iters": iters,
                    "steps": steps,
                    "default": steps == head.config.steps,
                    **f,
                    "passes": passes(f),
                }
            )
            rows.append(
                [
                    arm,
                    seed,
                    iters,
                    steps,
                    *(f"{100 * f[k]:.1f}" for k in f),
                    "yes" if passes(f) else "no",
                ]
            )
            print(rows[-1], flush=True)
    return results, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--iters", default="3000,20000", help="training steps to evaluate at")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed, first-seed+1, ...")
    ap.add_argument("--arms", default=",".join(ARMS), help=f"comma-separated, of {list(ARMS)}")
    ap.add_argument("--samples", type=int, default=20_000)
    ap.add_argument("--jobs", type=int, default=1, help="arms trained in parallel processes")
    ap.add_argument("--no-write", action="store_true", help="print only (validation runs)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    evals = [int(n) for n in args.iters.split(",")]
    arms = args.arms.split(",")
    for arm in arms:
        if arm not in ARMS:
            ap.error(f"unknown arm {arm!r}; valid: {', '.join(ARMS)}")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    tasks = [(arm, seed, evals, args.samples) for arm in arms for seed in seeds]
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            done = list(pool.map(run_arm, *zip(*tasks, strict=True)))
    else:
        done = [run_arm(*task) for task in tasks]
    results = [r for res, _ in done for r in res]
    rows = [row for _, rs in done for row in rs]
    header = [
        "arm",
        "seed",
        "train steps",
        "steps",
        "+ mode %",
        "- mode %",
        "between %",
        "outside %",
        "passes",
    ]
    table = markdown_table(header, rows)
    print(table)
    if args.no_write:
        return
    sizes = {"bimodal": (1, 1, 1, 64, 2), "servo": (33, 8, 8, 256, 3)}
    cost = {
        name: {o: step_ms(o, *size) for o in ("flow", "shortcut")} for name, size in sizes.items()
    }
    for c in cost.values():
        c["shortcut_over_flow"] = c["shortcut"] / c["flow"]
    print(cost)
    write_result(
        "bimodal",
        {
            "task": "c ~ U[-1, 1], a = 0.5 c +- 0.4, horizon 1, width 64, depth 2, Adam 3e-3 "
            "with a cosine decay to 0, batch 256",
            "near": NEAR,
            "evaluated_at": evals,
            "seeds": list(seeds),
            "samples": args.samples,
            "results": results,
            "train_step_ms_batch256": cost,
            "train_step_sizes": {
                k: dict(zip(("cond", "horizon", "action", "width", "depth"), v, strict=True))
                for k, v in sizes.items()
            },
            "markdown": table,
        },
    )


if __name__ == "__main__":
    main()
