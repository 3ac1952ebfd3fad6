"""Rendering (PyBullet TinyRenderer) and tag detection (OpenCV aruco, SUBPIX) per frame.

For each camera (640x480 f = 600 px, 320x240 f = 300 px), board preset ("single", "grid2x2"),
supersampling factor (1, 2) and sampling set (A, B, C): `--poses` seeded poses from the shared
sampler (every corner >= 20 px inside the image), one render and one detection each. Reports
the median ms per frame for rendering and for detection, the detection rate (every tag of the
board found), and the detected-vs-analytic corner error (median, p95, max px).

    .venv/bin/python benchmarks/render_detect.py      # -> benchmarks/results/render_detect.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from _common import RESULTS, write_result

from diffhead.sim import BOARD_PRESETS, SAMPLING_SETS, Camera
from diffhead.sim.detect import TagDetector
from diffhead.sim.render import PyBulletScene

CAMERAS = {"640x480": Camera(), "320x240": Camera(320, 240, 300.0, 300.0, 159.5, 119.5)}


def run_case(
    camera: Camera, board_name: str, supersample: int, set_name: str, poses: int, seed: int
) -> dict:
    board = BOARD_PRESETS[board_name]
    T_wc = SAMPLING_SETS[set_name].sample(poses, np.random.default_rng(seed), board, camera)
    detector = TagDetector(board)
    render_ms, detect_ms, errors, found = [], [], [], []
    with PyBulletScene(board, camera, supersample=supersample) as scene:
        scene.render(T_wc[0])  # warm-up
        for T in T_wc:
            t0 = time.perf_counter()
            image = scene.render(T)
            t1 = time.perf_counter()
            uv, ok = detector.detect(image)
            t2 = time.perf_counter()
            render_ms.append(1e3 * (t1 - t0))
            detect_ms.append(1e3 * (t2 - t1))
            errors.append(np.linalg.norm(uv - camera.project(board.corners, T), axis=-1))
            found.append(ok)
    err = np.concatenate(errors)
    err = err[np.isfinite(err)]
    return {
        "camera": f"{camera.width}x{camera.height}",
        "board": board_name,
        "supersample": supersample,
        "set": set_name,
        "poses": poses,
        "render_ms_median": float(np.median(render_ms)),
        "detect_ms_median": float(np.median(detect_ms)),
        "detection_rate": float(np.mean(found)),
        "corner_err_px_median": float(np.median(err)),
        "corner_err_px_p95": float(np.percentile(err, 95)),
        "corner_err_px_max": float(err.max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS / "render_detect.json")
    args = parser.parse_args()
    rows = []
    for camera in CAMERAS.values():
        for board_name in BOARD_PRESETS:
            for supersample in (1, 2):
                for set_name in SAMPLING_SETS:
                    row = run_case(camera, board_name, supersample, set_name, args.poses, args.seed)
                    rows.append(row)
                    print(
                        " ".join(
                            f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                            for k, v in row.items()
                        ),
                        flush=True,
                    )
    write_result(
        "render_detect",
        {
            "renderer": "PyBullet ER_TINY_RENDERER (DIRECT), shadow off, no segmentation mask",
            "detector": "OpenCV aruco ArucoDetector, DICT_APRILTAG_36h11, CORNER_REFINE_SUBPIX",
            "timing": "median ms per frame, one process, warm scene",
            "rows": rows,
        },
        out=args.out,
    )


if __name__ == "__main__":
    main()
