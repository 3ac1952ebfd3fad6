"""The paper's Table III: GraphVS vs GraphDiffVS on Sets A, B, C, beside the paper's numbers
(`diffhead.bench.paper.TABLE_III`).

`compare(policies, sets, trials, seed)` evaluates every policy on every set (frozen episodes of
`seed`, 0 for the tables) and returns a JSON-ready dict; `format_table(result)` prints it.
SR is the primary criterion (TE < 1 cm and RE < 1 deg); TE (cm) and RE (deg) are means over
the successful episodes (None when there is none).
"""

from __future__ import annotations

from diffhead.bench.evaluate import Policy, evaluate
from diffhead.bench.failures import failure_table
from diffhead.bench.paper import TABLE_III

__all__ = [
    "compare",
    "format_table",
]


def compare(
    policies: dict[str, Policy],
    sets: list[str],
    trials: int = 100,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """{"trials", "seed", "rows": [{"method", "set", "sr" (%), "te_cm", "re_deg",
    "sr_paper_criterion" (%), "feature_losses", "smoothness" (mean |a_t - a_t-1| over the last
    20 steps, `Report.smoothness_mean`), "failures" (the cause of every miss,
    `bench.failures.failure_table`), "paper": {...} or None}]}."""
    rows = []
    for s in sets:
        for name, policy in policies.items():
            r = evaluate(policy, s, trials=trials, seed=seed, traces=trials, progress=progress)
            none = not r.success().any()
            rows.append(
                {
                    "method": name,
                    "set": s,
                    "sr": 100 * r.sr,
                    "te_cm": None if none else 100 * r.te_mean,
                    "re_deg": None if none else r.re_mean,
                    "sr_paper_criterion": 100 * r.sr_paper,
                    "feature_losses": r.feature_losses,
                    "smoothness": r.smoothness_mean,
                    "failures": failure_table(r),
                    "paper": TABLE_III.get(name, {}).get(s),
                }
            )
    return {"trials": trials, "seed": seed, "criterion": "TE < 1 cm and RE < 1 deg", "rows": rows}


def _cell(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_table(result: dict) -> str:
    """Table III as text: ours and the paper's SR / TE / RE for every (set, method) row."""
    head = (
        f"{'Set':<4}{'Method':<13}{'SR %':>7}{'paper':>7}{'TE cm':>8}{'paper':>7}"
        f"{'RE deg':>8}{'paper':>7}"
    )
    lines = [
        f"Table III ({result['trials']} trials per set, seed {result['seed']}, "
        f"success: {result['criterion']})",
        head,
        "-" * len(head),
    ]
    for r in result["rows"]:
        p = r["paper"] or {}
        lines.append(
            f"{r['set']:<4}{r['method']:<13}{_cell(r['sr'], '.0f'):>7}"
            f"{_cell(p.get('sr'), '.0f'):>7}{_cell(r['te_cm'], '.2f'):>8}"
            f"{_cell(p.get('te_cm'), '.2f'):>7}{_cell(r['re_deg'], '.2f'):>8}"
            f"{_cell(p.get('re_deg'), '.2f'):>7}"
        )
    return "\n".join(lines)
