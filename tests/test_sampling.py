import numpy as np
import pytest

from diffhead.sim import SAMPLE_MARGIN_PX, SAMPLING_SETS, Camera, TagBoard
from diffhead.sim.sampling import get_sampling_set, visible_poses
from diffhead.sim.visibility import MIN_DEPTH


def test_sets_are_the_papers_table_ii():
    table = {"A": (0.3, 0.4, 0.8, 0.2), "B": (0.5, 0.4, 1.5, 0.5), "C": (1.0, 0.4, 2.0, 1.0)}
    for name, (l_xy, h_min, h_max, delta) in table.items():
        s = SAMPLING_SETS[name]
        assert (s.l_xy, s.h_min, s.h_max, s.delta) == (l_xy, h_min, h_max, delta)
        assert (s.yaw_min, s.yaw_max) == (-np.pi, np.pi)


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_sampled_poses_respect_ranges_and_see_every_corner(name):
    s, board, cam = SAMPLING_SETS[name], TagBoard(), Camera()
    T = s.sample(200, np.random.default_rng(0), board, cam)
    assert T.shape == (200, 4, 4)
    p = T[:, :3, 3]
    assert np.all(np.abs(p[:, :2]) <= s.l_xy)
    assert np.all((p[:, 2] >= s.h_min) & (p[:, 2] <= s.h_max))
    R = T[:, :3, :3]
    np.testing.assert_allclose(
        R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    # optical axis tilt from straight down: cos(tilt) = cos(roll) cos(pitch) >= cos(delta)^2
    cos_tilt = -R[:, 2, 2]
    assert np.all(cos_tilt >= np.cos(s.delta) ** 2 - 1e-12)
    pc = cam.to_camera(board.corners, T)
    assert np.all(pc[..., 2] >= MIN_DEPTH)
    uv = cam.project(board.corners, T)
    m = SAMPLE_MARGIN_PX
    assert np.all((uv >= m - 0.5) & (uv <= np.array([cam.width, cam.height]) - 0.5 - m))


def test_rejection_really_rejects_and_yaw_covers_the_circle():
    s, board, cam = SAMPLING_SETS["C"], TagBoard(), Camera()
    cand = s.draw(2000, np.random.default_rng(0))
    frac = visible_poses(cand, board, cam).mean()
    assert 0.01 < frac < 0.5
    T = s.sample(300, np.random.default_rng(1), board, cam)
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    assert yaw.min() < -2.5 and yaw.max() > 2.5


def test_sampling_is_seeded():
    s, board, cam = SAMPLING_SETS["B"], TagBoard(), Camera()
    a = s.sample(50, np.random.default_rng(7), board, cam)
    b = s.sample(50, np.random.default_rng(7), board, cam)
    c = s.sample(50, np.random.default_rng(8), board, cam)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_unknown_set_names_the_choices():
    with pytest.raises(ValueError, match="A, B, C"):
        get_sampling_set("D")


def test_grid_board_fits_every_set():
    board = TagBoard.grid(2, 2, tag_size=0.09, gap=0.02)
    for s in SAMPLING_SETS.values():
        T = s.sample(20, np.random.default_rng(0), board, Camera())
        assert visible_poses(T, board, Camera()).all()
