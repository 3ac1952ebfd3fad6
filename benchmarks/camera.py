"""Servoing with a camera that behaves like a real one: every shipped policy and the classical
controllers under per-frame corner noise, the camera's calibrated detector model and the
rendered camera itself, with the cause of every failure.

Rows: the shipped checkpoints (`diffhead.adapters.shipped_checkpoints()`) and `CLASSICAL`
(`pnp-pbvs-kf` / `pnp-hybrid-kf`: the filtered anchor, configured with the latency of the
camera it runs on, as a user configures it; `ibvs-mean` reads the true depth). Columns:
`gaussian:0.5:0` and `gaussian:1:0` (i.i.d. noise on the current corners each frame, goal
exact), `detector:camera` (the analytic model of the camera: per-view error, per-frame jitter,
blur, distortion, calibration error, 1 frame of latency) and `rendered:camera` (PyBullet +
the camera pipeline + OpenCV). Sets A, B, C, seed 0, success TE < 1 cm and RE < 1 deg;
analytic columns 100 episodes per set, rendered 30. Each cell records SR, the failure
classes (`diffhead.bench.failures`), the final TE of the successes and its wall time.

Cells are merged into the output file, so parts can be run separately:

    .venv/bin/python benchmarks/camera.py --rows classical \\
        --observations gaussian:0.5:0 gaussian:1:0 detector:camera   # -> results/camera.json
    .venv/bin/python benchmarks/camera.py --rows diffusionvs-pnp-abc --observations rendered:camera
    .venv/bin/python benchmarks/camera.py --rows default@kf     # the default behind its filter
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from _common import RESULTS, markdown_table, write_result

from diffhead.adapters import ServoPolicy, shipped_checkpoints
from diffhead.bench import evaluate
from diffhead.bench.failures import failure_table
from diffhead.control import FILTERED, make_controller
from diffhead.control.filtered import FilteredPnPPBVS
from diffhead.sim import BOARD_PRESETS
from diffhead.sim.observation import describe_observation

CLASSICAL = ("pnp-pbvs", "pnp-hybrid", "pnp-pbvs-kf", "pnp-hybrid-kf", "ibvs-mean")
OBSERVATIONS = ("gaussian:0.5:0", "gaussian:1:0", "detector:camera", "rendered:camera")
TRIALS, RENDERED_TRIALS, SEED = 100, 30, 0


def camera_latency(observation: str) -> int:
    """The frames of latency of an observation model (0 unless it is a camera's)."""
    return int(describe_observation(observation).get("camera", {}).get("latency", 0))


def make_row(name: str, observation: str, board: str | None = None):
    """A controller (a filtered one set to the observation's latency), or a checkpoint (a
    shipped name or a path) as it was saved, then any of these options, each after an `@`:
    `samples=<k>` (draws averaged per plan), `visibility` (its safety filter), `kf` (behind
    its corner filter, `ServoPolicy.corner_filter`, set to the observation's latency, as a
    user configures it), e.g. `runs/x/policy@samples=8@visibility@kf`."""
    if name in FILTERED:
        law = "hybrid" if name == "pnp-hybrid-kf" else "paper"
        return FilteredPnPPBVS(board, law=law, latency=camera_latency(observation))
    if name in CLASSICAL:
        return make_controller(name, board)
    base, *options = name.split("@")
    policy = ServoPolicy.load(base)
    for option in options:
        if option.startswith("samples="):
            policy.decoder.samples = int(option.removeprefix("samples="))
        elif option == "visibility":
            policy.safety = "visibility"
        elif option == "kf":
            latency = camera_latency(observation)
            policy.corner_filter = {**(policy.corner_filter or {}), "latency": latency}
        else:
            raise ValueError(
                f"unknown row option {option!r} in {name!r}; valid: samples=<k>, visibility, kf"
            )
    return policy


def split_board(name: str) -> tuple[str, str | None]:
    """A row's name without its `@board=<preset>` option, and that board (None: the row's own
    board, a checkpoint's or one 0.2 m tag), e.g. `pnp-hybrid-kf@board=grid2x2` runs the
    classical anchor on the graph pair's board, over the same episodes as the graph pair."""
    parts = name.split("@")
    boards = [p.removeprefix("board=") for p in parts if p.startswith("board=")]
    if len(boards) > 1 or (boards and boards[0] not in BOARD_PRESETS):
        raise ValueError(f"{name!r}: one @board=<preset> at most, from {sorted(BOARD_PRESETS)}")
    return "@".join(p for p in parts if not p.startswith("board=")), (boards or [None])[0]


def cell(name: str, set_name: str, observation: str, trials: int, seed: int) -> dict:
    t0 = time.perf_counter()
    row, board = split_board(name)
    report = evaluate(
        make_row(row, observation, board),
        set_name,
        trials=trials,
        seed=seed,
        observation=observation,
        board=board,
        traces=trials,
        progress=False,
    )
    te = 1e3 * np.asarray(report.te)[report.success()]
    return {
        "sr": report.sr,
        "sr_paper": report.sr_paper,
        "sr_strict": float(report.success("strict").mean()),
        "trials": trials,
        "success_te_mm": {
            "mean": float(te.mean()) if len(te) else None,
            "median": float(np.median(te)) if len(te) else None,
            "max": float(te.max()) if len(te) else None,
        },
        "feature_losses": report.feature_losses,
        "failures": failure_table(report),
        "policy": report.config["policy"],
        "observation": report.config["observation"],
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--rows",
        nargs="+",
        default=["all"],
        help="row names, or 'classical' / 'learned' / 'all' (default)",
    )
    ap.add_argument("--observations", nargs="+", default=list(OBSERVATIONS))
    ap.add_argument("--sets", nargs="+", default=["A", "B", "C"])
    ap.add_argument("--trials", type=int, default=TRIALS, help="episodes per analytic cell")
    ap.add_argument("--rendered-trials", type=int, default=RENDERED_TRIALS)
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("--name", default="camera")
    args = ap.parse_args()
    rows: list[str] = []
    for r in args.rows:
        if r in ("classical", "all"):
            rows += list(CLASSICAL)
        if r in ("learned", "all"):
            rows += shipped_checkpoints()
        if r not in ("classical", "learned", "all"):
            rows.append(r)
    path = RESULTS / f"{args.name}.json"
    measured: dict[str, dict] = {}
    for row in dict.fromkeys(rows):
        measured.setdefault(row, {})
        for obs in args.observations:
            trials = args.rendered_trials if obs.startswith("rendered") else args.trials
            for set_name in args.sets:
                c = cell(row, set_name, obs, trials, args.seed)
                measured[row][f"{set_name}/{obs}"] = c
                print(
                    f"{row:28s} {set_name}/{obs:16s} SR {100 * c['sr']:5.1f} %  TE succ "
                    f"median {c['success_te_mm']['median'] or float('nan'):.2f} mm  "
                    f"{c['wall_s']:.0f} s  {c['failures']['causes']}",
                    flush=True,
                )
    # read now, not at the start: another invocation may have merged its rows meanwhile
    old = json.loads(path.read_text()) if path.is_file() else {}
    results: dict[str, dict] = old.get("results", {})
    for row, cells in measured.items():
        results.setdefault(row, {}).update(cells)
    keys = sorted({k for r in results.values() for k in r}, key=lambda k: (k[2:], k[0]))
    table = [
        [row] + [f"{100 * results[row][k]['sr']:.0f}" if k in results[row] else "" for k in keys]
        for row in results
    ]
    print(markdown_table(["policy"] + keys, table))
    write_result(
        args.name,
        {
            "config": {
                "seed": args.seed,
                "criterion": "TE < 1 cm and RE < 1 deg",
                "trials": {"analytic": args.trials, "rendered": args.rendered_trials},
                "observations": {o: describe_observation(o) for o in OBSERVATIONS},
                "command_last": "benchmarks/camera.py "
                + " ".join(
                    f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}"
                    for k, v in vars(args).items()
                ),
            },
            "results": results,
        },
    )


if __name__ == "__main__":
    main()
