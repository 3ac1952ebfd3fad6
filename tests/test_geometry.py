import numpy as np
import pytest

from diffhead.geometry import pose_errors, se3_exp, se3_inv, skew, so3_exp, so3_log


def _expm_series(xi: np.ndarray) -> np.ndarray:
    """exp of the 4x4 twist matrix by its Taylor series (oracle)."""
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = skew(xi[3:]), xi[:3]
    out, term = np.eye(4), np.eye(4)
    for k in range(1, 60):
        term = term @ M / k
        out = out + term
    return out


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return so3_exp(axis * rng.uniform(0, np.pi, size=(n, 1)))


def test_se3_exp_matches_matrix_exponential_series():
    rng = np.random.default_rng(0)
    xi = rng.normal(size=(20, 6))
    xi[:5, 3:] *= 1e-7  # tiny rotations use the series branch
    xi[5:8, 3:] = 0.0
    T = se3_exp(xi)
    for i in range(len(xi)):
        np.testing.assert_allclose(T[i], _expm_series(xi[i]), atol=1e-12)


def test_so3_log_inverts_exp_at_every_angle():
    rng = np.random.default_rng(1)
    axis = rng.normal(size=(7, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angles = np.array([0.0, 1e-9, 1e-5, 0.5, 2.0, np.pi - 1e-4, np.pi - 1e-9])
    w = axis * angles[:, None]
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-7)


def test_so3_log_at_exactly_pi_returns_a_valid_axis():
    R = np.diag([1.0, -1.0, -1.0])[None]  # pi about x
    w = so3_log(R)
    assert np.isclose(np.linalg.norm(w), np.pi)
    np.testing.assert_allclose(so3_exp(w), R, atol=1e-12)


def test_se3_inv_is_the_inverse():
    rng = np.random.default_rng(2)
    T = se3_exp(rng.normal(size=(5, 6)))
    np.testing.assert_allclose(se3_inv(T) @ T, np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-12)


def test_pose_errors_known_values_and_small_angles():
    T_wd = np.eye(4)[None].repeat(3, 0)
    T_wc = T_wd.copy()
    T_wc[0, :3, 3] = [3.0, 4.0, 0.0]
    T_wc[1, :3, :3] = so3_exp(np.array([0.0, 0.0, np.radians(30.0)]))
    T_wc[2, :3, :3] = so3_exp(np.array([np.radians(1e-6), 0.0, 0.0]))
    te, re = pose_errors(T_wc, T_wd)
    np.testing.assert_allclose(te, [5.0, 0.0, 0.0])
    np.testing.assert_allclose(re, [0.0, 30.0, 1e-6], rtol=1e-6, atol=1e-12)


def test_pose_errors_are_relative_to_the_goal_rotation():
    rng = np.random.default_rng(3)
    R = _random_rotations(4, rng)
    T_wd, T_wc = np.eye(4)[None].repeat(4, 0), np.eye(4)[None].repeat(4, 0)
    T_wd[:, :3, :3] = R
    T_wc[:, :3, :3] = R @ so3_exp(np.array([0.0, 0.2, 0.0]))
    np.testing.assert_allclose(pose_errors(T_wc, T_wd)[1], np.degrees(0.2))


def test_se3_exp_rejects_wrong_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        se3_exp(np.zeros((3, 5)))
