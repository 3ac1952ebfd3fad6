"""Servoing under visual uncertainty: learned heads beside the classical controllers that read
the same corners, under every observation model, with the cause of every failure.

Set A (and `--sets`), 100 frozen episodes of seed 0, success TE < 1 cm and RE < 1 deg. Rows:
the shipped noise-aware policies (Set A; `-abc`: Sets A, B, C mixed; `-pnp-`: the pose PnP
estimates from the corners as an input), their noise-free stage-1 checkpoints (`-exact`), the
stage-1 diffusion policy replanning every step (`diffusionvs-exact@1`, the n_act ablation),
and the classical controllers: `pnp-pbvs` / `pnp-hybrid` read only the corners (PnP on the
current and the goal view), `ibvs-mean` reads the true depth. Columns (Set A): exact corners,
the calibrated `detector` model, Gaussian noise on the current corners only (0.25 / 0.5 / 1 px,
a goal view averaged over many frames), 0.5 px on the goal view too; Sets B and C: exact and
detector. `--rendered` adds PyBullet + OpenCV episodes for the named rows (slow: about 5 min
per row at 100 episodes).

    .venv/bin/python benchmarks/noise.py                      # -> results/noise.json
    .venv/bin/python benchmarks/noise.py --only-rendered --rendered diffusionvs pnp-pbvs \\
        --name noise_rendered                                 # -> results/noise_rendered.json
"""

from __future__ import annotations

import argparse

import numpy as np
from _common import markdown_table, write_result

from diffhead.adapters import ServoPolicy
from diffhead.bench import Report, evaluate
from diffhead.bench.failures import failure_table
from diffhead.control import CONTROLLERS, VisibilityFilter, make_controller

LEARNED = (
    "diffusionvs",
    "regression",
    "diffusionvs-pose",
    "regression-pose",
    "diffusionvs-abc",
    "diffusionvs-shortcut",
    "diffusionvs-shortcut-abc",
    "diffusionvs-pnp-abc",
    "regression-pnp-abc",
    "diffusionvs-shortcut-pnp-abc",
    "diffusionvs-exact",
    "regression-exact",
    "diffusionvs-exact@1",
)
CLASSICAL = ("pnp-pbvs", "pnp-hybrid", "ibvs-mean")
SET_A = ("exact", "detector", "gaussian:0.25:0", "gaussian:0.5:0", "gaussian:1:0", "gaussian:0.5")
OTHER_SETS = ("exact", "detector")


def make_policy(name: str):
    """A row by name: a controller or a shipped checkpoint, then any of these options, each
    after an `@`: `<n_act>` (its plan executed for n_act steps), `steps=<n>` (sampled in n
    steps), `samples=<k>` (the mean of k draws, `DiffusionDecoder.samples`), `visibility`
    (its twists through `control.VisibilityFilter` at its defaults) and `raw` (one draw and
    no safety filter: the network without the deployment settings its checkpoint carries),
    e.g. `diffusionvs-shortcut-pnp-abc@samples=8@visibility` or `pnp-pbvs@visibility`. A bare
    checkpoint name loads as shipped, with its deployment settings (the default policy's 8
    draws behind the filter); the rows recorded before 0.3 read a checkpoint without them,
    which `@raw` reproduces."""
    base, *options = name.split("@")
    if base in CONTROLLERS:
        policy = make_controller(base)
    else:  # an `@<n_act>` option is the checkpoint's own n_act, set as it loads
        n_act = [int(option) for option in options if option.isdigit()]
        raw = {"samples": 1, "safety": None} if "raw" in options else {}
        policy = ServoPolicy.load(base, n_act=n_act[-1] if n_act else None, **raw)
    filtered = False
    for option in options:
        if option == "visibility":
            filtered = True
        elif not isinstance(policy, ServoPolicy):
            raise ValueError(f"{base!r} is a controller: it takes only the @visibility option")
        elif option.startswith("steps="):
            policy.decoder.sampling = {"steps": int(option.removeprefix("steps="))}
        elif option.startswith("samples="):
            policy.decoder.samples = int(option.removeprefix("samples="))
        elif option.isdigit() or option == "raw":
            continue  # given to ServoPolicy.load above
        else:
            raise ValueError(
                f"unknown row option {option!r} in {name!r}; valid: <n_act>, steps=<n>, "
                "samples=<k>, visibility, raw"
            )
    return VisibilityFilter(policy) if filtered else policy


def run_row(
    name: str, set_name: str, observation: str, trials: int, seed: int, max_steps=None
) -> Report:
    """The `evaluate` report of row `name` on one set, every episode's trace kept."""
    return evaluate(
        make_policy(name),
        set_name,
        trials=trials,
        seed=seed,
        observation=observation,
        max_steps=max_steps,
        traces=trials,
        progress=False,
    )


def cell(name: str, set_name: str, observation: str, trials: int, seed: int) -> dict:
    report = run_row(name, set_name, observation, trials, seed)
    return {
        "sr": report.sr,
        "sr_paper": report.sr_paper,
        "te_mean_mm": 1e3 * report.te_mean,
        "re_mean_deg": report.re_mean,
        "feature_losses": report.feature_losses,
        "smoothness": float(np.mean(report.smoothness)),
        "failures": failure_table(report),
        "observation": report.config["observation"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", nargs="+", default=list(LEARNED + CLASSICAL))
    ap.add_argument("--sets", nargs="+", default=["A", "B", "C"])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rendered", nargs="*", default=[], help="rows to also run rendered")
    ap.add_argument("--only-rendered", action="store_true")
    ap.add_argument("--name", default="noise")
    args = ap.parse_args()
    columns = (
        []
        if args.only_rendered
        else [("A", o) for o in SET_A] + [(s, o) for s in args.sets if s != "A" for o in OTHER_SETS]
    )
    rows = [r for r in args.rows if not args.only_rendered or r in args.rendered]
    results: dict[str, dict] = {}
    for row in rows:
        results[row] = {}
        todo = columns + ([("A", "rendered")] if row in args.rendered else [])
        for set_name, obs in todo:
            results[row][f"{set_name}/{obs}"] = cell(row, set_name, obs, args.trials, args.seed)
            c = results[row][f"{set_name}/{obs}"]
            print(
                f"{row:22s} {set_name}/{obs:16s} SR {100 * c['sr']:5.1f} %  "
                f"failures {c['failures']['causes']}",
                flush=True,
            )
    keys = list(dict.fromkeys(k for r in results.values() for k in r))
    table = [
        [row] + [f"{100 * results[row][k]['sr']:.0f}" if k in results[row] else "" for k in keys]
        for row in results
    ]
    print(markdown_table(["policy"] + keys, table))
    write_result(
        args.name,
        {
            "config": {
                "trials": args.trials,
                "seed": args.seed,
                "criterion": "TE < 1 cm and RE < 1 deg",
                "rows": rows,
                "columns": keys,
            },
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
