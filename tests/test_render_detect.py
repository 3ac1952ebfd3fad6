"""PyBullet rendering + OpenCV tag detection against the analytic projection."""

from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest

pytest.importorskip("pybullet")
cv2 = pytest.importorskip("cv2")

from diffhead.sim import BOARD_PRESETS, SAMPLING_SETS, Camera, TagBoard  # noqa: E402
from diffhead.sim.detect import DEFAULT_REFINE, TagDetector  # noqa: E402
from diffhead.sim.render import PyBulletScene, opencv_to_opengl, projection_matrix  # noqa: E402
from diffhead.sim.texture import board_texture  # noqa: E402

SMALL = Camera(320, 240, 300.0, 300.0, 159.5, 119.5)


def _top_down(x: float = 0.0, y: float = 0.0, z: float = 0.5, yaw: float = 0.0) -> np.ndarray:
    """Camera looking straight down (camera x = world x, camera y = world -y at yaw 0)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [x, y, z]
    return T


def _set_a_poses(n: int, camera: Camera, board: TagBoard, seed: int) -> np.ndarray:
    """n seeded Set-A poses (n, 4, 4) from the shared sampler (every corner >= 20 px inside)."""
    return SAMPLING_SETS["A"].sample(n, np.random.default_rng(seed), board, camera)


def _errors(scene: PyBulletScene, detector: TagDetector, poses: np.ndarray):
    """Per pose: detected minus analytic corners (N, 2) and found flags."""
    errors, found = [], []
    for T in poses:
        uv, ok = detector.detect(scene.render(T))
        errors.append(uv - scene.camera.project(scene.board.corners, T))
        found.append(ok)
    return np.stack(errors), np.array(found)


def test_top_down_corner_order_matches_board_order(scene):
    T = _top_down(0.03, -0.02, 0.55)
    uv, found = TagDetector(scene.board, refine="subpix").detect(scene.render(T))
    assert found
    np.testing.assert_allclose(uv, scene.camera.project(scene.board.corners, T), atol=0.6)


def test_grid_board_corner_order_and_ids():
    board = TagBoard.grid(2, 2, first_id=10)
    with PyBulletScene(board, Camera()) as s:
        T = _top_down(0.01, 0.02, 0.7)
        uv, found = TagDetector(board, refine="subpix").detect(s.render(T))
    assert found and uv.shape == (16, 2)
    np.testing.assert_allclose(uv, s.camera.project(board.corners, T), atol=0.6)


def test_rasterizer_pixel_centres_match_camera_k(scene):
    """The principal-point correction: column i is covered iff its centre u = i is inside the
    projected tag edge, to 0.05 px (same for rows)."""
    for shift in (-0.05, 0.05):
        T = _top_down()
        T[0, 3] = -(0.5 + shift) / 1200  # 1200 px/m at z = 0.5: left edge at u = 200 + shift
        T[1, 3] = (0.5 + shift) / 1200  # top edge at v = 120 + shift
        uv = scene.camera.project(scene.board.corners, T)
        assert np.allclose(uv[0], [200 + shift, 120 + shift])
        dark = scene.render(T)[..., 0] < 128
        assert np.argmax(dark[200]) == (201 if shift > 0 else 200)
        assert np.argmax(dark[:, 300]) == (121 if shift > 0 else 120)


def test_set_a_corner_error_against_analytic_projection(scene):
    errors, found = _errors(
        scene,
        TagDetector(scene.board, refine="subpix"),
        _set_a_poses(30, Camera(), scene.board, seed=0),
    )
    assert found.all()
    err = np.linalg.norm(errors, axis=-1)
    assert np.median(err) <= 0.5 and err.max() <= 1.5
    assert np.all(np.abs(errors.reshape(-1, 2).mean(0)) < 0.1)  # no principal-point bias


def test_small_camera_renders_and_detects():
    board = TagBoard()
    with PyBulletScene(board, SMALL) as s:
        assert s.render(_top_down()).shape == (240, 320, 3)
        errors, found = _errors(
            s, TagDetector(board, refine="subpix"), _set_a_poses(10, SMALL, board, seed=1)
        )
    assert found.all()
    err = np.linalg.norm(errors, axis=-1)
    assert np.median(err) <= 0.5 and err.max() <= 1.5


def test_grid_board_set_a_poses_all_detected():
    """The grid2x2 preset's tags are 0.09 m: fewer pixels per tag, so aliasing costs more."""
    board = BOARD_PRESETS["grid2x2"]
    with PyBulletScene(board, Camera()) as s:
        errors, found = _errors(
            s, TagDetector(board, refine="subpix"), _set_a_poses(8, Camera(), board, seed=2)
        )
    assert found.all()
    err = np.linalg.norm(errors, axis=-1)
    assert np.median(err) <= 0.6 and err.max() <= 1.5


def test_supersampling_reduces_corner_error():
    board, poses = TagBoard(), _set_a_poses(4, Camera(), TagBoard(), seed=3)
    detector = TagDetector(board, refine="subpix")
    medians = []
    for k in (1, 2):
        with PyBulletScene(board, Camera(), supersample=k) as s:
            medians.append(np.median(np.linalg.norm(_errors(s, detector, poses)[0], axis=-1)))
    assert medians[1] < 0.8 * medians[0]


def test_partly_visible_board_gives_valid_mask():
    board = TagBoard.grid(2, 2)
    with PyBulletScene(board, Camera()) as s:
        T = _top_down(0.3, 0.0, 0.6)  # the left column of tags is outside the image
        uv, valid = TagDetector(board, refine="subpix").detect_points(s.render(T))
    inside = Camera().in_image(Camera().project(board.corners, T), margin=5).reshape(4, 4)
    assert valid.tolist() == np.repeat(inside.all(1), 4).tolist()
    assert 0 < valid.sum() < 16 and np.isnan(uv[~valid]).all() and np.isfinite(uv[valid]).all()


def test_ids_not_on_the_board_are_ignored():
    with PyBulletScene(TagBoard.grid(2, 2), Camera()) as s:
        T = _top_down(z=0.8)
        image = s.render(T)
        uv, found = TagDetector(TagBoard(first_id=2), refine="subpix").detect(image)
        expected = s.camera.project(s.board.corners[8:12], T)  # tag id 2 of the 2x2 board
    assert found
    np.testing.assert_allclose(uv, expected, atol=0.6)
    uv, found = TagDetector(TagBoard(first_id=5), refine="subpix").detect(image)
    assert not found and np.isnan(uv).all()


def test_default_refinement_resolves_a_1mm_move_better_than_subpix(scene):
    """The default is chosen by the pose it yields (benchmarks/detector_choice.py): PnP on the
    goal view and on a view 1 mm away must see the move; its corners carry a constant offset
    (the refinement's pixel convention), which cancels between the two views."""
    from diffhead.control.pnp import board_poses

    assert DEFAULT_REFINE == "apriltag"
    camera, board = Camera(), scene.board
    rng = np.random.default_rng(0)
    move_error = {}
    for refine in ("apriltag", "subpix"):
        detector, errs = TagDetector(board, refine=refine), []
        for T in _set_a_poses(6, camera, board, seed=5):
            d = rng.normal(size=3)
            T2 = T.copy()
            T2[:3, 3] += T[:3, :3] @ (1e-3 * d / np.linalg.norm(d))
            poses = []
            for pose in (T, T2):
                uv, ok = detector.detect_points(scene.render(pose))
                poses.append(board_poses(camera.normalize(uv)[None], ok[None], board.corners)[0][0])
            est = (poses[0] @ np.linalg.inv(poses[1]))[:3, 3]
            errs.append(np.linalg.norm(est - (np.linalg.inv(T) @ T2)[:3, 3]))
        move_error[refine] = np.median(errs)
    assert move_error["apriltag"] < 0.5e-3 < move_error["subpix"]
    errors, _ = _errors(scene, TagDetector(board), _set_a_poses(6, camera, board, seed=6))
    offset = errors.reshape(-1, 2).mean(0)
    assert np.all((0.3 < offset) & (offset < 0.6))  # the constant part
    assert np.abs(errors - offset).max() < 0.5  # the rest is small


def test_texture_layout_puts_opencv_markers_at_board_corners():
    board = TagBoard.grid(2, 3, gap=0.03, first_id=4)
    layout = board_texture(board, border=0.025, texels_per_cell=4)
    h, w = layout.image.shape
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    uv = layout.uv(board.corners[:, 0], board.corners[:, 1]).reshape(-1, 4, 2)
    for tag_id, quad in zip(board.ids, uv, strict=True):
        (left, top), (right, bottom) = quad[0] * [w, 1], quad[2] * [w, 1]
        top, bottom = (1 - top) * h, (1 - bottom) * h  # v = 0 is the image's bottom row
        tile = layout.image[round(top) : round(bottom), round(left) : round(right)]
        np.testing.assert_array_equal(
            tile, cv2.aruco.generateImageMarker(dictionary, tag_id, 32, borderBits=1)
        )
    assert layout.texels_per_metre == pytest.approx(32 / board.tag_size)
    assert layout.image[0].min() == 255 and layout.image[:, -1].min() == 255  # white border


def test_cv_gl_conversion_and_projection_of_the_principal_point():
    T = _top_down(0.1, -0.2, 0.6, yaw=0.7)
    np.testing.assert_allclose(opencv_to_opengl(opencv_to_opengl(T)), T)
    np.testing.assert_allclose(opencv_to_opengl(T)[:3, 2], -T[:3, 2])  # GL looks along -z
    P = projection_matrix(Camera(cx=300.0))
    ndc = P @ [0.0, 0.0, -1.0, 1.0]  # a point on the optical axis
    assert ndc[0] / ndc[3] == pytest.approx(2 * 300.0 / 640 - 1)


def test_scenes_coexist_and_close():
    before = set(os.listdir(tempfile.gettempdir()))
    a, b = PyBulletScene(TagBoard(), Camera()), PyBulletScene(TagBoard(), SMALL)
    assert a.render(_top_down()).shape == (480, 640, 3)
    assert b.render(_top_down()).shape == (240, 320, 3)
    a.close()
    a.close()
    with pytest.raises(RuntimeError, match="closed"):
        a.render(_top_down())
    assert b.render(_top_down()).shape == (240, 320, 3)
    b.close()
    assert set(os.listdir(tempfile.gettempdir())) <= before  # no texture left behind


def test_bad_input_raises_clear_errors(scene):
    with pytest.raises(ValueError, match="valid choices"):
        TagDetector(TagBoard(), refine="fast")
    with pytest.raises(ValueError, match="uint8"):
        TagDetector(TagBoard()).detect(np.zeros((48, 64, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        scene.render(np.eye(3))
    with pytest.raises(ValueError, match="finite"):
        scene.render(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="supersample"):
        PyBulletScene(TagBoard(), Camera(), supersample=0)
    with pytest.raises(ValueError, match="border"):
        PyBulletScene(TagBoard(), Camera(), border=-0.01)
    with pytest.raises(TypeError, match="TagBoard"):
        PyBulletScene(Camera(), TagBoard())
