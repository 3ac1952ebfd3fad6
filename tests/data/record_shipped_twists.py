"""Pin shipped checkpoints in shipped_twists.json (run from the repository root).

    python tests/data/record_shipped_twists.py --add NAME [NAME ...]   # pin new checkpoints

Existing pins, observations and head samples are never rewritten: a changed pin means a
shipped policy changed, which is what tests/test_shipped_checkpoints.py is there to catch.
New observations (two control steps of three Set-A envs, seed 7) are drawn only for a board
no pinned checkpoint uses yet.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from diffhead.adapters import ServoPolicy
from diffhead.obs import ServoObs
from diffhead.sim import ServoEnv
from diffhead.sim.board import as_board

PINS = Path(__file__).with_name("shipped_twists.json")
FIELDS = ("current", "desired", "valid", "points_star", "pose")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--add", nargs="+", required=True, help="shipped checkpoint names to pin")
    args = ap.parse_args()
    torch.set_num_threads(1)
    pins = json.loads(PINS.read_text())
    for name in args.add:
        if name in pins["twists"]:
            raise SystemExit(f"{name} is pinned already; a changed pin is a changed policy")
        policy = ServoPolicy.load(name)
        key = "board" if policy.board else "single_tag"
        if key not in pins["observations"]:
            env = ServoEnv(3, "A", board=as_board(policy.board), n_obs=1, seed=7)
            first = env.reset()
            second, _ = env.step(np.zeros((3, 6)))
            pins["observations"][key] = [
                {f: getattr(o, f).tolist() for f in FIELDS} for o in (first, second)
            ]
        policy.reset()
        twists = []
        for o in pins["observations"][key]:
            obs = ServoObs(
                **{f: np.asarray(o[f], dtype=bool if f == "valid" else None) for f in FIELDS}
            )
            twists.append(policy.act(obs).tolist())
        pins["twists"][name] = {"observations": key, "twists": twists}
        print(f"pinned {name}")
    PINS.write_text(json.dumps(pins))


if __name__ == "__main__":
    main()
