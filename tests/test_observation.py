"""Observation models (exact, gaussian, detector, rendered), their names and their records."""

import json

import numpy as np
import pytest

from diffhead.bench import evaluate
from diffhead.control import make_controller
from diffhead.sim import Camera, ServoEnv, TagBoard, as_board
from diffhead.sim.observation import (
    DetectorObservation,
    DetectorParams,
    check_observation,
    describe_observation,
    make_observation,
)
from diffhead.train import TrainConfig


def _clean(env, T):
    return env.camera.normalize(env.camera.project(env.board.corners, T))


@pytest.mark.parametrize(
    "spec", ["exact", "gaussian:0.5", "gaussian:1:0", "detector", "rendered", "rendered:subpix:2"]
)
def test_valid_names_parse_and_round_trip(spec):
    assert check_observation(spec) == spec
    if not spec.startswith("rendered"):
        model = make_observation(spec, TagBoard(), Camera(), 2)
        assert make_observation(model.spec, TagBoard(), Camera(), 2).to_dict() == model.to_dict()


@pytest.mark.parametrize(
    "spec, match",
    [
        ("perfect", "unknown observation model"),
        ("gaussian", "needs its std"),
        ("gaussian:-1", r"\[0, 100\]"),
        ("gaussian:nan", r"\[0, 100\]"),
        ("gaussian:a", "<px>"),
        ("exact:3", "takes no parameter"),
        ("rendered:sharp", "unknown refine"),
        ("rendered:subpix:0", "supersample"),
        ("detector:/nonexistent.json", "does not exist"),
        (3, "model name string"),
    ],
)
def test_bad_names_are_refused_naming_the_valid_ones(spec, match):
    with pytest.raises(ValueError, match=match):
        check_observation(spec)


def test_detector_goal_and_current_agree_at_the_same_pose():
    env = ServoEnv(16, "A", observation="detector", seed=3)
    obs = env.reset()
    assert obs.valid.all()

    class Same:  # start at the goal: the same view gives the same corners, as a renderer
        start = goal = env.T_wd

    obs = env.reset(episodes=Same)
    np.testing.assert_array_equal(obs.current[:, -1], obs.desired)
    err_px = (obs.desired - _clean(env, env.T_wd)) * env.camera.fx
    bias = np.asarray(env.observation.params.bias_px)
    resid = err_px - bias
    assert 0.01 < resid.std() < 0.5  # sub-pixel, not zero
    # a small move gives a new, partly correlated error; the episode's field is fixed
    xi = np.zeros((16, 6))
    xi[:, 0] = 0.002 / 0.05  # 2 mm along x in one step
    obs2, _ = env.step(xi)
    assert not np.array_equal(obs2.current[:, -1], obs.current[:, -1])


def test_detector_model_is_seeded_and_misses_tags_at_the_border():
    a = ServoEnv(8, "B", observation="detector", seed=5).reset()
    b = ServoEnv(8, "B", observation="detector", seed=5).reset()
    np.testing.assert_array_equal(a.current, b.current)
    params = DetectorParams.load()
    board, camera = TagBoard(), Camera()
    model = DetectorObservation(board, camera, 1, params)
    model.reset(np.arange(1), np.random.default_rng(0))
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = 0.5
    P = camera.to_camera(board.corners, T[None])
    _, ok = model.observe(np.arange(1), T[None], P, np.random.default_rng(0), goal=False)
    assert ok.all()
    T[0, 3] = -0.24  # slide the tag to the image edge: u of a corner ~ 319.5 + 600 * 0.34 / 0.5
    P = camera.to_camera(board.corners, T[None])
    _, ok = model.observe(np.arange(1), T[None], P, np.random.default_rng(0), goal=False)
    assert not ok.any()


def test_detector_model_file_is_validated_field_by_field(tmp_path):
    good = DetectorParams.load().to_dict()
    path = tmp_path / "m.json"
    for change, match in [
        ({"bias_px": [0.1]}, "bias_px"),
        ({"border_px": -100}, "border_px"),
        ({"min_side_px": -1}, "min_side_px"),
        ({"refine": "magic"}, "refine"),
        ({"components": []}, "components"),
        ({"side_exponent": float("inf")}, "side_exponent"),
        ({"tag_correlation": [[2.0] * 8] * 8}, "tag_correlation"),
        ({"colour": 1}, "unknown fields"),
    ]:
        path.write_text(json.dumps({**good, **change}))
        with pytest.raises(ValueError, match=match):
            check_observation(f"detector:{path}")
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        check_observation(f"detector:{path}")
    path.write_text(json.dumps(good))
    assert ServoEnv(2, observation=f"detector:{path}").observation.spec == f"detector:{path}"


def test_pnp_pbvs_reads_no_privileged_field_and_matches_the_paper_law_on_exact_corners():
    pytest.importorskip("cv2")
    env = ServoEnv(6, "A", seed=2)
    obs = env.reset()
    expected = make_controller("expert-paper").act(obs)
    obs.points = obs.points_star = obs.pose = None
    np.testing.assert_allclose(make_controller("pnp-pbvs").act(obs), expected, atol=1e-6)
    obs.valid[0, 1] = False  # an undetected corner: that env gets a zero twist
    twist = make_controller("pnp-hybrid").act(obs)
    assert np.all(twist[0] == 0) and np.all(np.abs(twist[1:]).sum(-1) > 0)


def test_pnp_pbvs_converges_on_detector_observations_and_uses_the_board():
    pytest.importorskip("cv2")
    r = evaluate(
        make_controller("pnp-hybrid"), "A", trials=4, seed=1, observation="detector", progress=False
    )
    assert r.sr == 1.0 and r.config["observation"]["name"] == "detector"
    assert "bias_px" in r.config["observation"]["params"]
    grid = make_controller("pnp-pbvs", board="grid2x2")
    r = evaluate(grid, "A", trials=2, seed=1, max_steps=5, progress=False)
    assert r.config["board"] == as_board("grid2x2").to_dict()


def test_train_config_records_the_observation_and_reads_old_pixel_noise():
    cfg = TrainConfig(observation="gaussian:0.5:0")
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    old = cfg.to_dict()
    del old["observation"]
    old["pixel_noise"] = 0.5
    assert TrainConfig.from_dict(old).observation == "gaussian:0.5:0"  # current corners only
    old["pixel_noise"] = 0.0
    assert TrainConfig.from_dict(old).observation == "exact"
    with pytest.raises(ValueError, match="unknown observation model"):
        TrainConfig(observation="blurry")
    assert describe_observation("rendered") == {
        "name": "rendered",
        "refine": "apriltag",
        "supersample": 1,
    }


def test_calibration_fits_a_model_that_loads(tmp_path):
    pytest.importorskip("pybullet")
    from diffhead.cli import main

    out = tmp_path / "model.json"
    assert main(["calibrate-detector", "--out", str(out), "--poses-per-set", "9", "--quiet"]) == 0
    params = DetectorParams.load(out)
    assert 0.2 < params.bias_px[0] < 0.7  # apriltag refinement's half-pixel convention
    assert all(0 < c["sigma_px"] < 0.5 for c in params.components)
    assert "calibrate-detector" in params.calibration["command"]


def test_calibration_without_detections_says_so():
    from diffhead.sim.calibrate import fit_detector_model

    n = 200
    m = {
        "ok": np.zeros(n, bool),
        "ok2": np.zeros(n, bool),
        "error": np.zeros((n, 2)),
        "error2": np.zeros((n, 2)),
        "z": np.zeros((n, 4)),
        "z2": np.zeros((n, 4)),
        "side": np.ones(n),
    }
    with pytest.raises(ValueError, match="detected in both views"):
        fit_detector_model(m)


def test_rendered_env_releases_its_renderer():
    pytest.importorskip("pybullet")
    with ServoEnv(1, observation="rendered", seed=0) as env:
        env.reset()
        scene = env.observation._scene
    assert scene._client is None


def test_a_model_built_for_another_world_is_refused():
    model = make_observation("detector", TagBoard(), Camera(), 4)
    assert ServoEnv(4, observation=model).observation is model
    with pytest.raises(ValueError, match="built for 4 envs"):
        ServoEnv(3, observation=model)


def test_pnp_pbvs_solves_a_goal_view_again_only_when_it_changes():
    pytest.importorskip("cv2")
    env = ServoEnv(3, "A", seed=4)
    obs = env.reset()
    controller = make_controller("pnp-pbvs")
    first = controller.act(obs)
    np.testing.assert_array_equal(controller.act(obs), first)
    fresh = make_controller("pnp-pbvs")
    obs = env.reset(mask=np.array([False, True, False]))  # a new goal for env 1 only
    np.testing.assert_array_equal(controller.act(obs), fresh.act(obs))


def test_a_config_saved_before_rotation_error_reads_as_the_run_it_was():
    # a pose-error run saved before the option used the sine; other runs never read it
    cfg = TrainConfig(with_pose=True, with_pose_error=True, rotation_error="sin")
    old = cfg.to_dict()
    del old["rotation_error"]
    assert TrainConfig.from_dict(old) == cfg
    plain = TrainConfig()
    old = plain.to_dict()
    del old["rotation_error"]
    assert TrainConfig.from_dict(old).to_dict() == plain.to_dict()  # what resume compares
