"""Validate the `detector` observation model against held-out rendered frames.

For each board, `measure_detector` renders and detects fresh poses of Sets A, B, C (seed 1; the
shipped model was fitted on seed 0), each pose twice (a small random camera motion apart), plus
the border and distance sweeps. The model draws its error for exactly the same true corners
(one random field per pose pair, as per episode in the world). Compared, rendered vs model:

* per-corner error (u and v, px): two-sample KS statistic;
* per-frame pose error of single-view PnP (RMS 3-D error of the board corners, mm);
* relative-motion error between the two views of a pair (PnP on each, RMS error of the
  estimated corner motion, mm): what a servo loop near its goal is sensitive to;
* the detection rate on the poses and on the two sweeps.

    .venv/bin/python benchmarks/detector_model.py   # -> results/detector_model.json + .png
"""

from __future__ import annotations

import argparse

import numpy as np
from _common import RESULTS, markdown_table, write_result

from diffhead.control.pnp import board_points
from diffhead.sim import Camera, as_board
from diffhead.sim.calibrate import CALIBRATION_BOARDS, measure_detector
from diffhead.sim.observation import DetectorObservation, DetectorParams


def ks_statistic(a: np.ndarray, b: np.ndarray) -> float:
    """Two-sample Kolmogorov-Smirnov statistic sup |F_a - F_b|."""
    a, b = np.sort(np.ravel(a)), np.sort(np.ravel(b))
    grid = np.concatenate([a, b])
    fa = np.searchsorted(a, grid, side="right") / len(a)
    fb = np.searchsorted(b, grid, side="right") / len(b)
    return float(np.abs(fa - fb).max())


def pnp_errors(camera: Camera, board, uv_true, err1, ok1, uv_true2, err2, ok2):
    """Per-pair single-view PnP error (mm) of view 1 and relative-motion error (mm)."""
    corners = board.corners
    P1, s1 = board_points(camera.normalize(uv_true), np.ones(ok1.shape, bool), corners)
    P2, s2 = board_points(camera.normalize(uv_true2), np.ones(ok2.shape, bool), corners)
    Q1, t1 = board_points(camera.normalize(uv_true + np.nan_to_num(err1)), ok1, corners)
    Q2, t2 = board_points(camera.normalize(uv_true2 + np.nan_to_num(err2)), ok2, corners)
    good = s1 & s2 & t1 & t2 & ok1.all(-1) & ok2.all(-1)
    single = np.sqrt(((Q1 - P1) ** 2).sum(-1).mean(-1))[good] * 1e3
    relative = np.sqrt((((Q2 - Q1) - (P2 - P1)) ** 2).sum(-1).mean(-1))[good] * 1e3
    return single, relative


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", help="model JSON (default: the shipped calibration)")
    ap.add_argument("--poses-per-set", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1, help="held-out seed (calibration: 0)")
    ap.add_argument("--plot", default=str(RESULTS / "detector_model.png"))
    args = ap.parse_args()
    params = DetectorParams.load(args.model)
    camera = Camera()
    rng = np.random.default_rng(args.seed + 1000)
    results, rows, curves = {}, [], {}
    for name in CALIBRATION_BOARDS:
        board = as_board(name)
        N = board.num_points
        m = measure_detector(
            args.poses_per_set,
            boards=(name,),
            refine=params.refine,
            supersample=params.supersample,
            seed=args.seed,
            progress=False,
        )
        pairs = len(m["ok"]) // N
        uv1 = m["z"][:, :2].reshape(pairs, N, 2)
        uv2 = m["z2"][:, :2].reshape(pairs, N, 2)
        model = DetectorObservation(board, camera, pairs, params)
        idx = np.arange(pairs)
        model.reset(idx, rng)
        e1, e2 = model.error_px(idx, uv1), model.error_px(idx, uv2)
        P1 = np.concatenate([camera.normalize(uv1), np.ones((pairs, N, 1))], -1)
        _, mok1 = model.observe(idx, None, P1, rng, goal=False)
        r_ok1, r_ok2 = m["ok"].reshape(pairs, N), m["ok2"].reshape(pairs, N)
        r_e1, r_e2 = m["error"].reshape(pairs, N, 2), m["error2"].reshape(pairs, N, 2)
        r_single, r_rel = pnp_errors(camera, board, uv1, r_e1, r_ok1, uv2, r_e2, r_ok2)
        all_ok = np.ones_like(r_ok1)
        m_single, m_rel = pnp_errors(camera, board, uv1, e1, all_ok, uv2, e2, all_ok)
        sweep_model = _sweep_detection(params, m)
        res = {
            "pairs": pairs,
            "ks_corner_error_u": ks_statistic(r_e1[r_ok1][:, 0], e1[r_ok1][:, 0]),
            "ks_corner_error_v": ks_statistic(r_e1[r_ok1][:, 1], e1[r_ok1][:, 1]),
            "ks_pnp_error": ks_statistic(r_single, m_single),
            "ks_relative_error": ks_statistic(r_rel, m_rel),
            "rendered_median_pnp_error_mm": float(np.median(r_single)),
            "model_median_pnp_error_mm": float(np.median(m_single)),
            "rendered_median_relative_error_mm": float(np.median(r_rel)),
            "model_median_relative_error_mm": float(np.median(m_rel)),
            "rendered_detection_rate": float(r_ok1.mean()),
            "model_detection_rate": float(mok1.mean()),
            "border_sweep_rendered_rate": float(m["border_ok"].mean()),
            "border_sweep_model_rate": float(sweep_model["border"].mean()),
            "distance_sweep_rendered_rate": float(m["side_ok"].mean()),
            "distance_sweep_model_rate": float(sweep_model["side"].mean()),
        }
        results[name] = res
        ks_uv = f"{res['ks_corner_error_u']:.3f} / {res['ks_corner_error_v']:.3f}"
        rows.append(
            [
                name,
                pairs,
                ks_uv,
                f"{res['ks_pnp_error']:.3f}",
                f"{res['ks_relative_error']:.3f}",
                f"{res['rendered_median_pnp_error_mm']:.2f} / "
                f"{res['model_median_pnp_error_mm']:.2f}",
                f"{res['rendered_median_relative_error_mm']:.2f} / "
                f"{res['model_median_relative_error_mm']:.2f}",
                f"{res['rendered_detection_rate']:.3f} / {res['model_detection_rate']:.3f}",
                f"{res['border_sweep_rendered_rate']:.2f} / {res['border_sweep_model_rate']:.2f}",
            ]
        )
        curves[name] = {
            "rendered": (r_e1[r_ok1], r_single, r_rel),
            "model": (e1[r_ok1], m_single, m_rel),
        }
    print(
        markdown_table(
            [
                "board",
                "pairs",
                "KS corner u / v",
                "KS PnP",
                "KS relative",
                "PnP median mm (rendered / model)",
                "relative median mm (rendered / model)",
                "detected (r / m)",
                "border sweep detected (r / m)",
            ],
            rows,
        )
    )
    _plot(curves, args.plot)
    write_result(
        "detector_model",
        {
            "config": {
                "model": args.model or "shipped",
                "poses_per_set": args.poses_per_set,
                "seed": args.seed,
                "params": params.to_dict(),
            },
            "results": results,
            "plot": args.plot,
        },
    )


def _sweep_detection(params: DetectorParams, m: dict) -> dict[str, np.ndarray]:
    """The model's detection decision for the sweep tags (border margin, side length)."""
    return {
        "border": m["border_margin"] >= params.border_px,
        "side": m["side_px"] >= params.min_side_px,
    }


def _plot(curves: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(curves), 3, figsize=(13, 3.6 * len(curves)))
    titles = ("corner error u (px)", "single-view PnP error (mm)", "relative-motion error (mm)")
    for row, (board, c) in zip(np.atleast_2d(axes), curves.items(), strict=True):
        for k, ax in enumerate(row):
            for label, style in (("rendered", "-"), ("model", "--")):
                data = c[label][k][:, 0] if k == 0 else c[label][k]
                x = np.sort(data)
                ax.plot(x, np.linspace(0, 1, len(x)), style, label=label)
            ax.set_title(f"{board}: {titles[k]}")
            ax.set_ylabel("CDF")
            if k:
                ax.set_xscale("log")
            ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
