"""CornerEncoder (`diffhead.backbones.corners`): the paper's eq. 5 feature, the error-state and
pose features, and its input checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from diffhead.adapters import obs_to_tensors
from diffhead.backbones import CornerEncoder


def test_corner_encoder_is_current_frames_then_desired_paper_eq5():
    enc = CornerEncoder(n_points=4, n_obs=2, with_error=False)
    assert enc.feature_dim == 2 * 4 * (2 + 1) == 24
    assert CornerEncoder(with_error=False).feature_dim == 16  # the paper's 4 corners, one frame
    cur = torch.arange(2 * 2 * 4 * 2, dtype=torch.float32).view(2, 2, 4, 2)
    des = -1.0 - torch.arange(2 * 4 * 2, dtype=torch.float32).view(2, 4, 2)
    feature, state = enc({"current": cur, "desired": des})
    assert state is None and feature.shape == (2, 24)
    for i in range(2):
        # oldest frame first, corner by corner (x, y), then the desired corners
        assert feature[i, :8].tolist() == cur[i, 0].flatten().tolist()
        assert feature[i, 8:16].tolist() == cur[i, 1].flatten().tolist()
        assert feature[i, 16:].tolist() == des[i].flatten().tolist()
    assert enc.twist_scale({"current": cur}).tolist() == [[1.0] * 6] * 2
    valid = torch.tensor([[True] * 4, [True, False, True, True]])
    assert enc.can_act(valid).tolist() == [True, False]
    # the default appends features of the error state e = x_c - x_d (newest frame, eq. 4)
    with_error = CornerEncoder(n_points=4, n_obs=2)
    assert with_error.feature_dim > 24
    full, _ = with_error({"current": cur, "desired": des})
    assert full.shape == (2, with_error.feature_dim)
    assert full[:, :24].tolist() == feature.tolist()  # eq. 5 first, unchanged
    shift = torch.tensor([0.3, -0.2])  # same error, different corners
    moved, _ = with_error({"current": cur + shift, "desired": des + shift})
    torch.testing.assert_close(moved[:, 24:], full[:, 24:])
    other, _ = with_error({"current": cur, "desired": des + shift})
    assert not torch.allclose(other[:, 24:], full[:, 24:])


def test_corner_encoder_with_pose_appends_translation_and_two_rotation_columns(servo_obs):
    obs = obs_to_tensors(servo_obs(2))
    for with_error in (False, True):
        plain, _ = CornerEncoder(with_error=with_error)(obs)
        width = plain.shape[1]
        enc = CornerEncoder(with_error=with_error, with_pose=True)
        assert enc.feature_dim == width + 9
        feature, _ = enc(obs)
        assert feature.shape == (2, width + 9)
        torch.testing.assert_close(feature[:, :width], plain, rtol=0, atol=0)
        pose, tail = obs["pose"], feature[:, width:]
        torch.testing.assert_close(tail[:, 0:3], pose[:, :3, 3], rtol=0, atol=0)  # t
        torch.testing.assert_close(tail[:, 3:6], pose[:, :3, 0], rtol=0, atol=0)  # R column 0
        torch.testing.assert_close(tail[:, 6:9], pose[:, :3, 1], rtol=0, atol=0)  # R column 1
        with pytest.raises(ValueError, match="pose"):
            enc({k: v for k, v in obs.items() if k != "pose"})


@pytest.mark.parametrize(
    ("key", "shape", "match"),
    [
        ("current", (2, 1, 5, 2), "current"),
        ("current", (2, 2, 4, 2), "current"),
        ("current", (2, 4, 2), "current"),
        ("desired", (2, 4, 3), "desired"),
        ("desired", (3, 4, 2), "desired"),
    ],
)
def test_corner_encoder_bad_shapes_say_what_was_expected(key, shape, match):
    obs = {"current": torch.zeros(2, 1, 4, 2), "desired": torch.zeros(2, 4, 2)}
    obs[key] = torch.zeros(shape)
    with pytest.raises(ValueError, match=match):
        CornerEncoder()(obs)
    with pytest.raises(ValueError, match="n_points >= 1"):
        CornerEncoder(n_points=0)


def test_corner_encoder_rejects_nan():
    obs = {"current": torch.zeros(2, 1, 4, 2), "desired": torch.zeros(2, 4, 2)}
    obs["desired"][1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        CornerEncoder()(obs)


def test_pnp_pose_encoder_reads_the_corners_not_the_privileged_pose():
    from dataclasses import replace

    import numpy as np

    from diffhead.adapters import RegressionDecoder, ServoPolicy
    from diffhead.sim import ServoEnv
    from diffhead.sim.board import as_board

    corners = as_board(None).corners
    enc = CornerEncoder(with_pose=True, pose_points=corners)
    assert CornerEncoder.from_config(enc.config()).pose_points.tolist() == corners.tolist()
    with ServoEnv(num_envs=6, observation="exact", seed=4) as env:
        exact = env.reset(seed=4)
    # from exact corners the estimate is the true pose T_dc
    np.testing.assert_allclose(enc.estimate_pose(exact).pose, exact.pose, atol=1e-9)
    with ServoEnv(num_envs=6, observation="exact", seed=5) as env:
        other = env.reset(seed=5)  # other goals: the memo of the goal view must not serve them
    np.testing.assert_allclose(enc.estimate_pose(other).pose, other.pose, atol=1e-9)
    np.testing.assert_allclose(enc.estimate_pose(exact).pose, exact.pose, atol=1e-9)
    torch.manual_seed(0)
    decoder = RegressionDecoder.for_features(enc.feature_dim, horizon=2, width=32, depth=1)
    policy = ServoPolicy(enc, decoder, n_act=1)
    wrong = replace(exact, pose=np.tile(np.eye(4), (6, 1, 1)))
    np.testing.assert_array_equal(policy.act(wrong), policy.act(exact))  # obs.pose is unread
    seen = policy.observe(exact)  # what the collector stores and hands back
    np.testing.assert_array_equal(policy.act(seen, observed=True), policy.act(exact))
    plain = ServoPolicy(CornerEncoder(with_pose=True), policy.decoder, n_act=1)
    assert not np.allclose(plain.act(wrong), plain.act(exact))  # the true-pose encoder reads it


def test_board_poses_serves_a_repeated_view_from_its_last_two_calls(monkeypatch):
    from diffhead.control import pnp
    from diffhead.sim import ServoEnv
    from diffhead.sim.board import as_board

    corners = as_board(None).corners
    with ServoEnv(num_envs=3, observation="detector", seed=2) as env:
        obs = env.reset(seed=2)
    x, valid = obs.current[:, -1], obs.valid
    first = pnp.board_poses(x, valid, corners)
    solves = []
    solve = pnp._solve_board_poses
    monkeypatch.setattr(pnp, "_solve_board_poses", lambda *a: solves.append(1) or solve(*a))
    again = pnp.board_poses(x.copy(), valid.copy(), corners)  # same bytes: no second solve
    assert solves == [] and all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    again[0][:] = 0.0  # a caller's edits never reach the next caller
    np.testing.assert_array_equal(pnp.board_poses(x, valid, corners)[0], first[0])
    moved = x.copy()
    moved[0, 0, 0] += 1e-9  # any other view is solved
    other = pnp.board_poses(moved, valid, corners)
    assert solves == [1] and not np.array_equal(other[0][0], first[0][0])
    np.testing.assert_array_equal(other[0][1:], first[0][1:])
    pnp.board_poses(x, valid, corners)  # the call before the last: still kept
    assert solves == [1]
    third = moved.copy()
    third[1, 0, 0] += 1e-9
    pnp.board_poses(third, valid, corners)  # a third view pushes out the oldest kept one
    pnp.board_poses(x, valid, corners)
    pnp.board_poses(moved, valid, corners)
    assert solves == [1, 1, 1]


def test_goal_poses_solves_only_the_goals_that_changed(monkeypatch):
    from diffhead.control import pnp
    from diffhead.sim import ServoEnv
    from diffhead.sim.board import as_board

    corners = as_board(None).corners
    with ServoEnv(num_envs=4, observation="detector", seed=2) as env:
        desired = env.reset(seed=2).desired
        other = env.reset(seed=3).desired
    everything = np.ones(desired.shape[:2], dtype=bool)
    solve = pnp._solve_board_poses
    solved_rows = []
    monkeypatch.setattr(pnp, "_LAST_CALLS", {})  # no earlier test's solve serves these goals
    monkeypatch.setattr(
        pnp, "_solve_board_poses", lambda x, *a: solved_rows.append(len(x)) or solve(x, *a)
    )
    goals = pnp.GoalPoses(corners)
    first = goals(desired)
    for a, b in zip(first, solve(desired, everything, corners), strict=True):
        np.testing.assert_array_equal(a, b)
    first[0][:] = 0.0  # a caller's edits never reach the next call
    np.testing.assert_array_equal(goals(desired.copy())[0], solve(desired, everything, corners)[0])
    assert solved_rows == [4]  # the same goals again: nothing solved
    mixed = desired.copy()
    mixed[[1, 3]] = other[[1, 3]]  # two envs restarted with new goals
    T_db, ok = goals(mixed)
    assert solved_rows == [4, 2]
    for a, b in zip((T_db, ok), solve(mixed, everything, corners), strict=True):
        np.testing.assert_array_equal(a, b)
    goals(mixed[:3])  # another number of envs: every goal solved anew
    assert solved_rows == [4, 2, 3]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"pose_points": [[0.0, 0.0, 0.0]] * 4}, "needs with_pose"),
        ({"with_pose": True, "pose_points": [[0.0, 0.0]] * 4}, "4 finite 3D points"),
        ({"with_pose": True, "pose_points": "corners"}, "3D points"),
        ({"with_pose": True, "pose_points": [[0.0] * 3] * 3, "n_points": 3}, "at least 4"),
    ],
)
def test_pnp_pose_encoder_refuses_bad_points(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CornerEncoder(**kwargs)


def test_pose_error_features_are_the_direction_and_log_magnitude_of_t_and_rotation():
    from diffhead.backbones.corners import ERROR_EPS, LOG_SCALE
    from diffhead.geometry import se3_exp

    # a 0.02 rad turn about z with a small shift, a large move, and 60 / 120 deg turns about x
    twist = torch.tensor(
        [
            [0.003, -0.004, 0.0, 0.0, 0.0, 0.02],
            [0.3, 0.1, -0.2, 0.5, -0.4, 0.1],
            [0.1, 0.0, 0.0, np.pi / 3, 0.0, 0.0],
            [0.1, 0.0, 0.0, 2 * np.pi / 3, 0.0, 0.0],
        ]
    )
    pose = torch.as_tensor(se3_exp(twist.double().numpy()), dtype=torch.float32)
    obs = {"current": torch.zeros(4, 1, 4, 2), "desired": torch.zeros(4, 4, 2), "pose": pose}
    raw, _ = CornerEncoder(with_pose=True)(obs)
    t = pose[:, :3, 3]
    angle = twist[:, 3:].norm(dim=1)
    tails = {}
    for form, magnitude in (("angle", angle), ("sin", angle.sin())):
        enc = CornerEncoder(with_pose=True, with_pose_error=True, rotation_error=form)
        assert CornerEncoder.from_config(enc.config()).rotation_error == form
        feature, _ = enc(obs)
        assert feature.shape == (4, raw.shape[1] + 8) == (4, enc.feature_dim)
        torch.testing.assert_close(feature[:, : raw.shape[1]], raw, rtol=0, atol=0)
        tail = tails[form] = feature[:, raw.shape[1] :]
        torch.testing.assert_close(tail[:, :3], t / (t.norm(dim=1, keepdim=True) + ERROR_EPS))
        torch.testing.assert_close(tail[:, 3], torch.log(t.norm(dim=1) + ERROR_EPS) / LOG_SCALE)
        axis = twist[:, 3:] / angle[:, None]
        torch.testing.assert_close(tail[:, 4:7], axis, atol=1e-4, rtol=0)
        torch.testing.assert_close(tail[:, 7], torch.log(magnitude) / LOG_SCALE, atol=1e-4, rtol=0)
    # the sine folds 120 deg onto 60 deg, the angle does not
    torch.testing.assert_close(tails["sin"][2], tails["sin"][3], atol=1e-5, rtol=0)
    assert (tails["angle"][3, 7] - tails["angle"][2, 7]).item() > 0.1
    # a checkpoint config written before the option had the sine
    old = {k: v for k, v in enc.config().items() if k != "rotation_error"}
    assert CornerEncoder.from_config(old).rotation_error == "sin"
    assert CornerEncoder().rotation_error == "angle"
    with pytest.raises(ValueError, match="with_pose_error needs with_pose=True"):
        CornerEncoder(with_pose_error=True)
    with pytest.raises(ValueError, match="unknown rotation_error 'cos'; valid: angle, sin"):
        CornerEncoder(with_pose=True, with_pose_error=True, rotation_error="cos")
