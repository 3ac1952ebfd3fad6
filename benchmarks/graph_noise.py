"""The graph pair trained noise-aware: GraphVS and GraphDiffVS fine-tuned on the `detector`
model's corners, three training seeds per arm, same budget, teacher and start.

Each arm starts from its shipped checkpoint (`graphvs`, `graphdiffvs`: both trained 1.152M
frames from the official CNS encoder on exact corners, the arms differing only in the decoder
and its loss) and is fine-tuned by the sequence trainer (`diffhead.train.sequence`) for
`FRAMES` frames at `LR` (a third of the base rate, as the corner pair's fine-tunes) on Sets A,
B, C under `OBSERVATION`, with CNS's teacher (straight-line PBVS on the true pose), training
seeds `SEEDS`. The seeds spread the fine-tune, not the base run (the base run's own seed spread
is Table III's `table3_768k*.json`).

Steps (benchmarks/README.md has them in full):

    .venv/bin/python benchmarks/graph_noise.py train --arm graphvs --seed 1   # runs/graph_noise/
    .venv/bin/python benchmarks/camera.py --rows graphvs graphdiffvs <the six runs> \
        --observations detector --seed 1 --name graph_noise_validation           # the rule's
    .venv/bin/python benchmarks/camera.py --rows <classical> graphvs graphdiffvs <the runs> \
        --observations detector gaussian:0.5:0 --name graph_noise                # the table's
    .venv/bin/python benchmarks/graph_noise.py report   # -> results/graph_noise_report.json

The rule, fixed before any run was evaluated: per arm, the candidate is the seed whose SR sum
over A, B, C under `detector` on validation seed 1 (100 episodes per set) is highest (ties: the
lower seed). The pair ships (as `graphvs-detector` and `graphdiffvs-detector`) if each arm's
candidate is above its shipped arm in that sum; otherwise the runs stay results and logs.
"""

from __future__ import annotations

import argparse
import json
import statistics

from _common import RESULTS, ROOT, markdown_table, write_result

ARMS = ("graphvs", "graphdiffvs")
SEEDS = (1, 2, 3)
FRAMES = 384_000
LR = 3e-4
OBSERVATION = "detector"
RUNS = ROOT / "runs" / "graph_noise"
COLUMNS = ("detector", "gaussian:0.5:0")


def config(arm: str, seed: int):
    """The SequenceConfig of one arm and training seed."""
    from diffhead.train.sequence import SequenceConfig

    return SequenceConfig(
        backbone=arm,
        init="checkpoint",
        init_weights=arm,
        observation=OBSERVATION,
        frames=FRAMES,
        lr=LR,
        seed=seed,
        eval_every=FRAMES,  # one validation, at the end: the rule's evaluation is 100 episodes
        checkpoint_every=48_000,
    )


def run_folder(arm: str, seed: int):
    return RUNS / f"{arm}-s{seed}"


def _train(args: argparse.Namespace) -> None:
    import torch

    from diffhead.train import train

    torch.set_num_threads(args.threads)
    train(config(args.arm, args.seed), out=run_folder(args.arm, args.seed))


def _cells(name: str) -> dict:
    return json.loads((RESULTS / f"{name}.json").read_text())["results"]


def _row(arm: str, seed: int) -> str:
    return str(run_folder(arm, seed).relative_to(ROOT) / "policy")


def _sr_sum(cells: dict, row: str, observation: str) -> int | None:
    got = [cells.get(row, {}).get(f"{s}/{observation}") for s in "ABC"]
    return None if None in got else round(sum(100 * c["sr"] for c in got))


CLASSICAL = ("pnp-hybrid@board=grid2x2", "pnp-hybrid-kf@board=grid2x2")
"""The classical rows of the table: the expert law on PnP, unfiltered and filtered, on the graph
pair's board and episodes (what sees what the graph pair sees)."""


def _rule(validation: dict) -> dict:
    """The shipping rule on the validation cells (module docstring)."""
    rule = {}
    for arm in ARMS:
        sums = {seed: _sr_sum(validation, _row(arm, seed), OBSERVATION) for seed in SEEDS}
        shipped = _sr_sum(validation, arm, OBSERVATION)
        if None in sums.values() or shipped is None:
            raise SystemExit(f"validation cells missing for {arm}: run camera.py --seed 1 first")
        best = max(SEEDS, key=lambda s: (sums[s], -s))
        rule[arm] = {
            "sums": sums,
            "candidate": best,
            "shipped": shipped,
            "above": sums[best] > shipped,
        }
    return rule


def _srs(table: dict, rows: list[str], key: str) -> list[float] | None:
    got = [table.get(r, {}).get(key) for r in rows]
    return None if None in got else [100 * c["sr"] for c in got]


def _report(args: argparse.Namespace) -> None:
    rule = _rule(_cells("graph_noise_validation"))
    table = _cells("graph_noise")
    groups = {c: [c] for c in CLASSICAL}
    for arm in ARMS:  # behind the corner filter (@kf): the shipped arms and the rule's seed
        groups[arm] = [arm]
        groups[f"{arm}-detector"] = [_row(arm, s) for s in SEEDS]
        groups[f"{arm}@kf"] = [f"{arm}@kf"]
        groups[f"{arm}-detector@kf"] = [_row(arm, rule[arm]["candidate"]) + "@kf"]
    summary, lines = {}, []
    for column in COLUMNS:
        for name, rows in groups.items():
            cells = {s: _srs(table, rows, f"{s}/{column}") for s in "ABC"}
            if None in cells.values():
                continue
            summary[f"{name}/{column}"] = {
                s: {"per_seed": v, "mean": statistics.mean(v), "spread": max(v) - min(v)}
                for s, v in cells.items()
            }
            text = [
                f"{statistics.mean(v):.0f}"
                + (f" ({'/'.join(f'{x:.0f}' for x in v)})" if len(v) > 1 else "")
                for v in cells.values()
            ]
            lines.append([column, name, *text])
    print(markdown_table(["observation", "row", "A", "B", "C"], lines))
    print(json.dumps(rule, indent=1))
    write_result(
        "graph_noise_report",
        {
            "config": {a: config(a, SEEDS[0]).to_dict() for a in ARMS},
            "seeds": list(SEEDS),
            "rule": rule,
            "ships": all(r["above"] for r in rule.values()),
            "table": summary,
            "markdown": markdown_table(["observation", "row", "A", "B", "C"], lines),
        },
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="step", required=True)
    t = sub.add_parser("train", help="fine-tune one arm with one training seed (resumes)")
    t.add_argument("--arm", choices=ARMS, required=True)
    t.add_argument("--seed", type=int, choices=SEEDS, required=True)
    t.add_argument("--threads", type=int, default=1)
    t.set_defaults(fn=_train)
    r = sub.add_parser("report", help="the rule and the per-seed table from camera.py's cells")
    r.set_defaults(fn=_report)
    args = ap.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
