"""How many episodes fly the camera through the board plane (a known flaw of the analytic world).

The analytic observation models (`exact`, `gaussian`, `detector`) count a corner as visible
when it is in front of the camera and inside the image; they do not check that the camera is
on the tag's printed side. A camera that passes below the board (world z <= 0) then still
"sees" the tag, mirrored, where a renderer shows nothing. This counts, per set, the episodes
(100 frozen, seed 0, exact corners) in which the camera centre reaches z <= 0 before the
episode ends, for the expert, the image-only classical controller and the shipped policy.

    .venv/bin/python benchmarks/board_crossing.py   # -> results/board_crossing.json
"""

from __future__ import annotations

import numpy as np
from _common import markdown_table, write_result

from diffhead.adapters import ServoPolicy
from diffhead.bench import episodes
from diffhead.control import CONTROLLERS, make_controller
from diffhead.control.defaults import MAX_STEPS
from diffhead.sim import ServoEnv

ROWS = ("expert", "pnp-hybrid", "diffusionvs")


def crossings(name: str, set_name: str, trials: int = 100, seed: int = 0) -> int:
    """Episodes whose camera centre reaches world z <= 0 while the episode runs."""
    policy = make_controller(name) if name in CONTROLLERS else ServoPolicy.load(name)
    env = ServoEnv(trials, set_name, observation="exact", seed=seed)
    obs = env.reset(episodes=episodes(set_name, trials, seed))
    policy.reset()
    below, done = np.zeros(trials, dtype=bool), np.zeros(trials, dtype=bool)
    for _ in range(MAX_STEPS):
        twist = np.where(done[:, None], 0.0, policy.act(obs))
        obs, info = env.step(twist)
        below |= (env.T_wc[:, 2, 3] <= 0.0) & ~done
        done = info["done"]
    return int(below.sum())


def main() -> None:
    results = {row: {s: crossings(row, s) for s in "ABC"} for row in ROWS}
    print(
        markdown_table(["policy", "A", "B", "C"], [[row, *results[row].values()] for row in ROWS])
    )
    write_result(
        "board_crossing",
        {
            "config": {"trials": 100, "seed": 0, "observation": "exact"},
            "episodes_through_the_board": results,
        },
    )


if __name__ == "__main__":
    main()
