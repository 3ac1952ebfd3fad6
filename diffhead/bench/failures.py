"""Why an episode failed: one cause per failed episode of a `Report`, from its TE/RE trace.

Causes, checked in this order for an episode that missed the primary criterion:

* `tag lost`: a feature loss (the tag left the view or went undetected too long);
* `limit cycle near the goal`: within NEAR of the goal at the end, and TE still moving by more
  than its own final value over the last TAIL steps (circling, not settling);
* `stalled near the goal`: within NEAR of the goal at the end, nearly still (a wrong fixed
  point: a biased goal view, or a policy that stops short);
* `wrong direction`: ended further from the goal than it started;
* `too slow`: closer than at the start but outside NEAR at the timeout.

Independently of the cause, `large yaw` marks episodes whose start and goal differ by more
than LARGE_YAW_DEG about the optical axis, where point laws tend to retreat.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from diffhead.bench.report import Report
from diffhead.geometry import se3_inv
from diffhead.sim.camera import Camera
from diffhead.sim.episodes import Episodes
from diffhead.sim.episodes import episodes as draw_episodes

__all__ = [
    "CAUSES",
    "LARGE_YAW_DEG",
    "NEAR",
    "TAIL",
    "classify",
    "failure_table",
    "relative_yaw_deg",
    "report_episodes",
]

NEAR = (0.05, 5.0)
"""(m, deg): 'near the goal' for the causes above."""
TAIL = 50
"""Steps at the end of an episode over which motion is judged."""
LARGE_YAW_DEG = 150.0
CAUSES = (
    "tag lost",
    "limit cycle near the goal",
    "stalled near the goal",
    "wrong direction",
    "too slow",
)


def relative_yaw_deg(episodes: Episodes) -> np.ndarray:
    """(n,) |rotation about the camera's optical axis| from start to goal, degrees."""
    R = (se3_inv(episodes.goal) @ episodes.start)[:, :3, :3]
    return np.abs(np.rad2deg(np.arctan2(R[:, 1, 0], R[:, 0, 0])))


def classify(report: Report) -> list[str | None]:
    """One cause of `CAUSES` per episode, None for a success. Needs every episode traced
    (`evaluate(..., traces=trials)`)."""
    te_traces, re_traces = report.traces.get("te", []), report.traces.get("re", [])
    if len(te_traces) != report.trials:
        raise ValueError(
            f"classify needs a TE/RE trace of every episode; the report traced "
            f"{len(te_traces)} of {report.trials} (evaluate with traces=trials)"
        )
    success = report.success()
    causes: list[str | None] = []
    for i in range(report.trials):
        te, re = np.asarray(te_traces[i]), np.asarray(re_traces[i])
        n = report.steps[i] + 1  # trace entries of this episode (frozen after its end)
        te, re = te[:n], re[:n]
        if success[i]:
            causes.append(None)
        elif report.feature_loss[i]:
            causes.append("tag lost")
        elif te[-1] < NEAR[0] and re[-1] < NEAR[1]:
            tail = te[-TAIL:]
            moving = tail.max() - tail.min() > tail[-1]
            causes.append("limit cycle near the goal" if moving else "stalled near the goal")
        elif te[-1] > te[0]:
            causes.append("wrong direction")
        else:
            causes.append("too slow")
    return causes


def report_episodes(report: Report) -> Episodes:
    """The frozen episodes a report of `evaluate` ran, drawn again from its config."""
    cfg = report.config
    return draw_episodes(
        cfg["sampling"],
        cfg["trials"],
        cfg["seed"],
        board=cfg["board"],
        camera=Camera.from_dict(cfg["camera"]),
    )


def failure_table(report: Report, episodes: Episodes | None = None) -> dict:
    """Counts per cause, and how many failures (and episodes) had a large relative yaw.
    `episodes`: the report's (None: drawn again from its config, the set, trials, seed, board
    and camera `evaluate` recorded)."""
    causes = classify(report)
    if episodes is None:
        episodes = report_episodes(report)
    large = relative_yaw_deg(episodes) > LARGE_YAW_DEG
    failed = np.array([c is not None for c in causes])
    counts = Counter(c for c in causes if c is not None)
    return {
        "failures": int(failed.sum()),
        "causes": {c: int(counts.get(c, 0)) for c in CAUSES},
        "large_yaw_failures": int((failed & large).sum()),
        "large_yaw_episodes": int(large.sum()),
    }
