"""How many episodes fly the camera to the board plane, and what the barrier changes.

The 3D-point laws answer a goal rotated by about 180 deg about the optical axis by flipping
the camera through the board plane. The world ends such an episode in a feature loss (a camera
at or below the plane faces the board's back, `diffhead.sim.visibility.facing`), and the experts
keep the camera `BOARD_CLEARANCE` above the printed face (`diffhead.control.laws.plane_barrier`).
This counts, per set (100 frozen episodes, seed 0, exact corners), the episodes in which the
camera centre reaches world z <= 0 and the success rate, for the hybrid expert without the
barrier (the law as it was), the expert, the image-only classical controller and the shipped
policies.

    .venv/bin/python benchmarks/board_crossing.py   # -> results/board_crossing.json
"""

from __future__ import annotations

import numpy as np
from _common import markdown_table, write_result

from diffhead.adapters import ServoPolicy
from diffhead.bench import episodes
from diffhead.bench.report import CRITERIA
from diffhead.control import BOARD_CLEARANCE, CONTROLLERS, Expert, make_controller
from diffhead.sim import ServoEnv

ROWS = ("expert-no-barrier", "expert", "pnp-hybrid", "diffusionvs", "diffusionvs-exact")


def make_row(name: str):
    if name == "expert-no-barrier":
        return Expert(law="hybrid", clearance=None)
    return make_controller(name) if name in CONTROLLERS else ServoPolicy.load(name)


def crossings(name: str, set_name: str, trials: int = 100, seed: int = 0) -> dict:
    """Episodes whose camera centre reaches world z <= 0, and the success rate."""
    policy = make_row(name)
    env = ServoEnv(trials, set_name, observation="exact", seed=seed)
    obs = env.reset(episodes=episodes(set_name, trials, seed))
    policy.reset()
    below = np.zeros(trials, dtype=bool)
    while not env.done.all():
        done = env.done
        obs, info = env.step(np.where(done[:, None], 0.0, policy.act(obs)))
        below |= (env.T_wc[:, 2, 3] <= 0.0) & ~done
    te_max, re_max = CRITERIA["primary"]
    success = (info["te"] < te_max) & (info["re"] < re_max) & ~info["feature_loss"]
    return {"through_the_board": int(below.sum()), "sr": float(success.mean())}


def main() -> None:
    results = {row: {s: crossings(row, s) for s in "ABC"} for row in ROWS}
    head = ["policy", *(f"{s}: crossed / SR" for s in "ABC")]
    body = [
        [row, *(f"{c['through_the_board']} / {100 * c['sr']:.0f} %" for c in cells.values())]
        for row, cells in results.items()
    ]
    print(markdown_table(head, body))
    write_result(
        "board_crossing",
        {
            "config": {
                "trials": 100,
                "seed": 0,
                "observation": "exact",
                "board_clearance_m": BOARD_CLEARANCE,
            },
            "episodes": results,
        },
    )


if __name__ == "__main__":
    main()
