import itertools
from dataclasses import replace

import numpy as np
import pytest

from diffhead.bench import episodes
from diffhead.control import (
    BOARD_CLEARANCE,
    VISIBILITY_MARGIN_PX,
    Expert,
    PnPPBVS,
    VisibilityFilter,
    board_plane,
    image_border_barrier,
    project_twist,
)
from diffhead.geometry import se3_exp
from diffhead.sim import ServoEnv
from diffhead.sim.camera import Camera


class ConstantTwist:
    """A policy that drives every env with one fixed twist: it leaves the view for sure."""

    def __init__(self, twist):
        self.twist = np.asarray(twist, dtype=np.float64)
        self.resets = 0

    def reset(self, mask=None):
        self.resets += 1

    def act(self, obs):
        return np.tile(self.twist, (obs.batch_size, 1))


def _brute_force_projection(xi0, a, b):
    """min ||xi - xi0|| s.t. a xi >= b by enumerating active sets (a few constraints only)."""
    best = None
    for k in range(len(b) + 1):
        for S in itertools.combinations(range(len(b)), k):
            S = list(S)
            xi, lam = xi0.copy(), np.zeros(0)
            if S:
                A = a[S]
                lam = np.linalg.solve(A @ A.T, b[S] - A @ xi0)
                xi = xi0 + A.T @ lam
            if np.all(lam >= -1e-12) and np.all(a @ xi >= b - 1e-9):
                if best is None or np.linalg.norm(xi - xi0) < np.linalg.norm(best - xi0):
                    best = xi
    return best


def test_project_twist_is_the_exact_projection_and_leaves_feasible_rows_bit_for_bit():
    rng = np.random.default_rng(0)
    B, K = 40, 4
    a = rng.normal(size=(B, K, 6))
    b = rng.normal(size=(B, K))
    xi0 = rng.normal(size=(B, 6))
    out = project_twist(xi0, a, b, tol=1e-12, max_sweeps=5000)
    violated = (b - np.einsum("bki,bi->bk", a, xi0) > 1e-12).any(axis=1)
    assert violated.any() and (~violated).any()
    np.testing.assert_array_equal(out[~violated], xi0[~violated])
    for i in np.flatnonzero(violated):
        np.testing.assert_allclose(out[i], _brute_force_projection(xi0[i], a[i], b[i]), atol=1e-6)


def test_project_twist_one_constraint_is_the_closed_form():
    a = np.array([[[0.0, 0.0, 2.0, 0.0, 1.0, 0.0]]])
    xi0 = np.array([[0.1, 0.0, -1.0, 0.0, 0.0, 0.3]])
    b = np.array([[0.5]])
    out = project_twist(xi0, a, b)
    expected = xi0 + a[:, 0] * (0.5 - a[0, 0] @ xi0[0]) / (a[0, 0] @ a[0, 0])
    np.testing.assert_allclose(out, expected, atol=1e-12)


def test_image_border_barrier_rows_are_the_gaps_rate_of_change():
    rng = np.random.default_rng(1)
    P = rng.uniform(-0.2, 0.2, size=(3, 4, 3))
    P[..., 2] += 0.9
    x = P[..., :2] / P[..., 2:]
    lo, hi, rate = np.array([-0.5, -0.4]), np.array([0.5, 0.4]), 2.0
    a, b = image_border_barrier(x, P[..., 2], lo, hi, rate)
    assert a.shape == (3, 16, 6) and b.shape == (3, 16)
    xi, dt = rng.normal(size=(3, 6)) * 0.1, 1e-6
    # the points seen from the camera moved by exp(xi dt): P' = T^-1 P
    T = se3_exp(xi * dt)
    R, t = T[:, :3, :3], T[:, :3, 3]
    P_new = np.einsum("bji,bnj->bni", R, P - t[:, None])
    x_new = P_new[..., :2] / P_new[..., 2:]
    gap = lambda x: np.concatenate([x - lo, hi - x], axis=2).reshape(3, -1)  # noqa: E731
    np.testing.assert_allclose(
        np.einsum("bki,bi->bk", a, xi), (gap(x_new) - gap(x)) / dt, rtol=1e-4, atol=1e-8
    )
    np.testing.assert_allclose(b, -rate * gap(x))


def _run(policy, steps=200, sampling="A", n=8, seed=3):
    env = ServoEnv(n, sampling, seed=seed)
    obs = env.reset()
    policy.reset()
    c = env.camera
    least_margin, least_height = np.inf, np.inf
    for _ in range(steps):
        obs, info = env.step(policy.act(obs))
        P = obs.points  # the true corners in the camera frame (privileged: for the check)
        u, v = np.moveaxis(c.to_pixels(P[..., :2] / P[..., 2:]), -1, 0)
        margin = np.minimum.reduce([u + 0.5, c.width - 0.5 - u, v + 0.5, c.height - 0.5 - v])
        active = ~info["done"]
        if active.any():
            least_margin = min(least_margin, margin[active].min())
            least_height = min(least_height, board_plane(P)[1][active].min())
    return info, least_margin, least_height


@pytest.mark.parametrize(
    "twist",
    [
        [0.3, 0.0, 0.0, 0.0, 0.0, 0.0],  # sideways: the tag slides out of the image
        [0.0, 0.0, 0.0, 0.0, 0.6, 0.0],  # a pan: the same, by rotation
        [0.0, 0.0, 0.4, 0.0, 0.0, 0.0],  # straight at the board: the tag outgrows the image
    ],
)
def test_filter_keeps_a_runaway_policy_in_view_and_above_the_board(twist):
    info, _, _ = _run(ConstantTwist(twist))
    assert info["feature_loss"].all()  # the test's premise: unfiltered, every env loses the tag
    policy = ConstantTwist(twist)
    info, margin, height = _run(VisibilityFilter(policy))
    assert not info["feature_loss"].any()
    assert margin > VISIBILITY_MARGIN_PX - 1.0  # one step's linearization error at most
    assert height > BOARD_CLEARANCE - 1e-3  # to first order in the step
    assert policy.resets == 1  # reset() reaches the wrapped policy


def test_filter_keeps_the_camera_on_the_printed_side():
    # the paper's point law without its plane barrier answers this half-turn goal (Set A,
    # seed 0, episode 89) by flying the camera through the board plane: the tag shows its back
    eps = episodes("A", 100, 0)
    eps = replace(eps, start=eps.start[89:90], goal=eps.goal[89:90])
    for filtered in (False, True):
        policy = Expert(law="paper", clearance=None)
        policy = VisibilityFilter(policy) if filtered else policy
        env = ServoEnv(1, "A", seed=0)
        obs = env.reset(episodes=eps)
        least = np.inf
        for _ in range(200):
            obs, info = env.step(policy.act(obs))
            least = min(least, board_plane(obs.points)[1][0])
        if filtered:
            assert least > BOARD_CLEARANCE - 1e-3  # to first order in the step
            assert not info["feature_loss"][0] and info["te"][0] < 0.01
        else:
            assert least < 0 and info["feature_loss"][0]


def test_filter_slows_only_twists_that_rush_a_corner_to_the_border():
    env = ServoEnv(16, "B", seed=5)
    obs = env.reset()
    filt = VisibilityFilter(PnPPBVS())
    twist = filt.policy.act(obs)  # the start's full-gain twist: some envs rush the border
    out = filt.filter(twist, obs)
    slowed = np.any(out != twist, axis=1)
    assert slowed.any() and (~slowed).any()
    small = 0.01 * twist  # starts lie 20 px inside the image: a slow approach is allowed
    np.testing.assert_array_equal(filt.filter(small, obs), small)
    # an env with an undetected corner passes through unchanged, whatever its twist
    obs.valid[0, 0] = False
    wild = np.full((16, 6), 5.0)
    assert np.array_equal(filt.filter(wild, obs)[0], wild[0])
    assert not np.array_equal(filt.filter(wild, obs)[1], wild[1])


def test_filter_refuses_bad_input():
    policy = ConstantTwist(np.zeros(6))
    with pytest.raises(TypeError, match="reset"):
        VisibilityFilter(object())
    for kwargs, match in (
        ({"margin_px": -1.0}, "margin_px"),
        ({"margin_px": float("nan")}, "margin_px"),
        ({"margin_px": True}, "margin_px"),
        ({"margin_px": 240.0}, "no image"),
        ({"rate": 0.0}, "rate"),
        ({"clearance": -0.1}, "clearance"),
        ({"clearance": "high"}, "clearance"),
    ):
        with pytest.raises(ValueError, match=match):
            VisibilityFilter(policy, **kwargs)
    env = ServoEnv(2, "A", seed=0)
    obs = env.reset()
    filt = VisibilityFilter(policy)
    with pytest.raises(ValueError, match=r"\(2, 6\)"):
        filt.filter(np.zeros((3, 6)), obs)
    with pytest.raises(ValueError, match="corners"):
        VisibilityFilter(policy, board="grid2x2").act(obs)


def test_filter_reads_the_wrapped_policy_board_and_camera():
    filt = VisibilityFilter(PnPPBVS(board="grid2x2"), camera=Camera(width=320, height=240))
    assert filt.board == PnPPBVS(board="grid2x2").board
    assert filt.n_obs == 1
    assert "VisibilityFilter(PnPPBVS" in repr(filt)
