"""Failure causes from TE/RE traces (`diffhead.bench.failures`)."""

import numpy as np
import pytest

from diffhead.bench import Report, episodes, evaluate
from diffhead.bench.failures import classify, failure_table, relative_yaw_deg, report_episodes
from diffhead.control import Expert


def _report(te_traces, re_traces, feature_loss):
    n = len(te_traces)
    return Report(
        config={},
        te=[t[-1] for t in te_traces],
        re=[r[-1] for r in re_traces],
        feature_loss=feature_loss,
        steps=[len(t) - 1 for t in te_traces],
        converge_step=[None] * n,
        smoothness=[0.0] * n,
        traces={"te": te_traces, "re": re_traces},
    )


def test_each_cause_is_recognised():
    T = 120
    ramp = list(np.linspace(0.3, 0.0001, T))
    cycle = [0.3] * 60 + [0.02 + 0.015 * np.sin(k) for k in range(60)]
    stall = list(np.linspace(0.3, 0.02, 60)) + [0.02] * 60
    away = list(np.linspace(0.3, 0.6, T))
    slow = list(np.linspace(0.3, 0.2, T))
    small, big = [0.05] * T, [20.0] * T
    report = _report(
        [ramp, ramp, cycle, stall, away, slow],
        [small, small, [2.0] * T, [2.0] * T, big, big],
        [False, True, False, False, False, False],
    )
    assert classify(report) == [
        None,
        "tag lost",
        "limit cycle near the goal",
        "stalled near the goal",
        "wrong direction",
        "too slow",
    ]


def test_classify_needs_every_episode_traced_and_counts_large_yaw():
    r = evaluate(Expert(), "A", trials=8, seed=2, progress=False)
    with pytest.raises(ValueError, match="traces=trials"):
        classify(r)
    r = evaluate(Expert(), "A", trials=8, seed=2, traces=8, progress=False)
    eps = episodes("A", 8, 2)
    table = failure_table(r, eps)
    assert table["failures"] == 0 and sum(table["causes"].values()) == 0
    yaw = relative_yaw_deg(eps)
    assert yaw.shape == (8,) and np.all((yaw >= 0) & (yaw <= 180))
    assert table["large_yaw_episodes"] == int((yaw > 150).sum())
    assert failure_table(r) == table  # without episodes: the report's own, drawn again
    grid = evaluate(Expert(), "B", trials=4, seed=3, board="grid2x2", traces=4, progress=False)
    again = report_episodes(grid)
    want = episodes("B", 4, 3, board="grid2x2")
    np.testing.assert_array_equal(again.start, want.start)
    np.testing.assert_array_equal(again.goal, want.goal)
