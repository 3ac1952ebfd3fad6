"""ImageObserver: real-image observations (detected corners -> normalized ServoObs)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("cv2")

from diffhead.bench import episodes  # noqa: E402
from diffhead.sim import Camera, ImageObserver, PyBulletScene, TagBoard  # noqa: E402


@pytest.fixture(scope="module")
def scene():
    with PyBulletScene(TagBoard(), Camera()) as s:
        yield s


def test_observations_match_the_analytic_projection(scene):
    camera, board = Camera(), TagBoard()
    ep = episodes("A", 3, seed=4)
    observer = ImageObserver(camera, board, n_obs=2)
    observer.set_goal(scene.render(ep.goal[0]))
    obs = observer.observe(scene.render(ep.start[0]))
    obs.validate()
    assert obs.current.shape == (1, 2, 4, 2) and obs.points is None and obs.pose is None
    truth = camera.normalize(camera.project(board.corners, ep.start[0]))
    goal = camera.normalize(camera.project(board.corners, ep.goal[0]))
    px = 1.5 / camera.fx  # 1.5 px in normalized units
    assert np.abs(obs.current[0, -1] - truth).max() < px
    assert np.abs(obs.desired[0] - goal).max() < px
    assert obs.valid.all()
    nxt = observer.observe(scene.render(ep.start[1]))
    np.testing.assert_array_equal(nxt.current[0, 0], obs.current[0, -1])  # history shifts


def test_a_frame_without_the_tag_is_marked_invalid(scene):
    camera = Camera()
    ep = episodes("A", 1, seed=4)
    observer = ImageObserver(camera, TagBoard())
    with pytest.raises(RuntimeError, match="set_goal"):
        observer.observe(scene.render(ep.start[0]))
    observer.set_goal(scene.render(ep.goal[0]))
    away = ep.start[0].copy()
    away[:3, 3] += [5.0, 0.0, 0.0]  # the tag is out of view
    obs = observer.observe(scene.render(away))
    assert not obs.valid.any() and np.all(np.isfinite(obs.current))
    with pytest.raises(ValueError, match="whole board"):
        observer.set_goal(scene.render(away))
