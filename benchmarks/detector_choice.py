"""Choose the world's corner refinement by the pose it yields, not by its median corner error.

For each candidate (refinement x supersampling) on the default board (one 0.2 m tag), on
Set-A goal poses of the validation seed:

* median corner error (px), the usual figure of merit;
* single-view PnP error at the goal (RMS 3-D error of the tag corners, mm; rotation, deg);
* whether a 1 mm camera move is resolved: PnP on the goal view and on the view 1 mm away,
  error of the estimated move (mm, median) and the fraction of moves estimated to < 0.5 mm;
* closed loop: `PnPPBVS` (paper law) on rendered + detected frames, `--episodes` Set-A
  episodes, SR at 1 cm / 1 deg and mean TE of the successes.

    .venv/bin/python benchmarks/detector_choice.py   # -> results/detector_choice.json
"""

from __future__ import annotations

import argparse

import numpy as np
from _common import markdown_table, write_result

from diffhead.bench import evaluate
from diffhead.bench.episodes import episodes
from diffhead.control import PnPPBVS
from diffhead.control.pnp import board_poses
from diffhead.geometry import rotation_angle, se3_exp, se3_inv
from diffhead.sim import Camera, TagBoard
from diffhead.sim.detect import DEFAULT_REFINE, TagDetector
from diffhead.sim.render import PyBulletScene

CANDIDATES = (("none", 1), ("subpix", 1), ("contour", 1), ("apriltag", 1), ("subpix", 2))


def open_loop(refine: str, supersample: int, goals: np.ndarray, rng: np.random.Generator):
    """Corner error, single-view PnP error and 1 mm-move error over goal poses (k, 4, 4)."""
    board, camera = TagBoard(), Camera()
    detector = TagDetector(board, refine=refine)
    corner_err, pnp_mm, pnp_deg, move_err = [], [], [], []
    with PyBulletScene(board, camera, supersample=supersample) as scene:
        for T in goals:
            d = rng.normal(size=3)
            T2 = T @ se3_exp(np.concatenate([1e-3 * d / np.linalg.norm(d), np.zeros(3)])[None])[0]
            views = []
            for pose in (T, T2):
                uv, ok = detector.detect_points(scene.render(pose))
                if not ok.all():
                    break
                truth = camera.project(board.corners, pose[None])[0]
                corner_err.append(np.linalg.norm(uv - truth, axis=-1))
                T_cb, solved = board_poses(camera.normalize(uv)[None], ok[None], board.corners)
                if not solved[0]:
                    break
                views.append((T_cb[0], se3_inv(pose)))  # estimated / true board-in-camera
            if len(views) < 2:
                continue
            (est1, true1), (est2, true2) = views
            P_est, P_true = _points(est1, board), _points(true1, board)
            pnp_mm.append(1e3 * np.sqrt(((P_est - P_true) ** 2).sum(-1).mean()))
            pnp_deg.append(np.rad2deg(rotation_angle((est1[:3, :3].T @ true1[:3, :3])[None]))[0])
            # the camera's move seen in the first camera's frame: T_c1c2 = T_c1b T_c2b^-1
            move_est = (est1 @ se3_inv(est2))[:3, 3]
            move_true = (true1 @ se3_inv(true2))[:3, 3]
            move_err.append(1e3 * np.linalg.norm(move_est - move_true))
    move_err = np.array(move_err)
    return {
        "frames_solved": len(move_err),
        "corner_error_median_px": float(np.median(np.concatenate(corner_err))),
        "pnp_error_median_mm": float(np.median(pnp_mm)),
        "pnp_rotation_median_deg": float(np.median(pnp_deg)),
        "move_1mm_error_median_mm": float(np.median(move_err)),
        "move_1mm_resolved": float((move_err < 0.5).mean()),
    }


def _points(T_cb: np.ndarray, board: TagBoard) -> np.ndarray:
    return board.corners @ T_cb[:3, :3].T + T_cb[:3, 3]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=40, help="goal poses for the open-loop rows")
    ap.add_argument("--episodes", type=int, default=30, help="closed-loop PnPPBVS episodes")
    ap.add_argument("--seed", type=int, default=1, help="validation seed (tables use 0)")
    args = ap.parse_args()
    goals = episodes("A", args.poses, args.seed).goal
    results, rows = {}, []
    for refine, supersample in CANDIDATES:
        name = f"rendered:{refine}" + (f":{supersample}" if supersample > 1 else "")
        r = open_loop(refine, supersample, goals, np.random.default_rng(args.seed))
        report = evaluate(
            PnPPBVS(), "A", trials=args.episodes, seed=args.seed, observation=name, progress=False
        )
        r.update(
            {
                "closed_loop_sr": report.sr,
                "closed_loop_te_mean_mm": 1e3 * report.te_mean,
                "closed_loop_feature_losses": report.feature_losses,
            }
        )
        results[name] = r
        rows.append(
            [
                name,
                f"{r['corner_error_median_px']:.2f}",
                f"{r['pnp_error_median_mm']:.2f} / {r['pnp_rotation_median_deg']:.3f}",
                f"{r['move_1mm_error_median_mm']:.2f} ({100 * r['move_1mm_resolved']:.0f} %)",
                f"{100 * r['closed_loop_sr']:.0f} %",
                f"{r['closed_loop_te_mean_mm']:.2f}",
                r["closed_loop_feature_losses"],
            ]
        )
        print(rows[-1], flush=True)
    print(
        markdown_table(
            [
                "observation",
                "corner error median px",
                "PnP at goal mm / deg",
                "1 mm move error mm (resolved < 0.5 mm)",
                "PnPPBVS SR",
                "PnPPBVS TE mm",
                "feature losses",
            ],
            rows,
        )
    )
    best = max(results, key=lambda k: results[k]["closed_loop_sr"])
    write_result(
        "detector_choice",
        {
            "config": {
                "poses": args.poses,
                "episodes": args.episodes,
                "seed": args.seed,
                "board": "single",
                "set": "A",
            },
            "results": results,
            "default": f"rendered:{DEFAULT_REFINE}",
            "best_closed_loop": best,
        },
    )


if __name__ == "__main__":
    main()
