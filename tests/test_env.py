import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from diffhead.control import DT, MAX_LOST_FRAMES, Expert
from diffhead.geometry import pose_errors, se3_exp, se3_inv
from diffhead.sim import ServoEnv, TagBoard
from diffhead.sim.env import HARD_TURN_DEG
from diffhead.sim.observation import CNS_JITTER_PX, describe_observation
from diffhead.sim.sampling import SAMPLING_SETS


def _env(B=4, **kw):
    env = ServoEnv(B, kw.pop("sampling", "A"), seed=kw.pop("seed", 0), **kw)
    return env, env.reset()


def test_observation_is_the_projection_of_the_true_state():
    env, obs = _env(n_obs=3)
    obs.validate()
    assert obs.current.shape == (4, 3, 4, 2) and obs.valid.all()
    cam, corners = env.camera, env.board.corners
    x = cam.normalize(cam.project(corners, env.T_wc))
    np.testing.assert_allclose(obs.current[:, -1], x, atol=1e-12)
    np.testing.assert_allclose(obs.current[:, 0], x, atol=1e-12)  # history starts filled
    np.testing.assert_allclose(
        obs.desired, cam.normalize(cam.project(corners, env.T_wd)), atol=1e-12
    )
    np.testing.assert_allclose(obs.points[..., :2] / obs.points[..., 2:], x, atol=1e-12)
    np.testing.assert_allclose(obs.pose, se3_inv(env.T_wd) @ env.T_wc, atol=1e-12)


def test_step_integrates_the_twist_in_the_camera_frame_and_shifts_history():
    env, obs0 = _env(n_obs=2)
    xi = np.random.default_rng(1).normal(scale=0.05, size=(4, 6))
    T0 = env.T_wc
    obs, info = env.step(xi)
    np.testing.assert_allclose(env.T_wc, T0 @ se3_exp(xi * DT), atol=1e-14)
    np.testing.assert_allclose(obs.current[:, 0], obs0.current[:, 1])
    te, re = pose_errors(env.T_wc, env.T_wd)
    np.testing.assert_allclose(info["te"], te)
    np.testing.assert_allclose(info["re"], re)
    assert set(info) == {"te", "re", "visible", "feature_loss", "timeout", "done", "steps"}
    assert np.all(info["steps"] == 1) and not info["done"].any()


def test_feature_loss_freezes_the_env_until_reset():
    env, _ = _env()
    xi = np.zeros((4, 6))
    xi[0, 0] = 50.0  # 2.5 m sideways in one step: the tag leaves the image
    _, info = env.step(xi)
    assert info["feature_loss"][0] and info["done"][0] and not info["visible"][0]
    assert not info["done"][1:].any()
    frozen = env.T_wc[0]
    obs_before = env.observe()
    obs, info = env.step(np.ones((4, 6)) * 0.01)
    np.testing.assert_array_equal(env.T_wc[0], frozen)
    np.testing.assert_array_equal(obs.current[0], obs_before.current[0])
    assert info["steps"][0] == 1 and np.all(info["steps"][1:] == 2)
    assert not obs.valid[0].all()
    obs = env.reset(mask=info["done"])
    assert not env.info()["done"].any() and env.steps[0] == 0 and np.all(env.steps[1:] == 2)


@pytest.mark.parametrize("observation", ["exact", "gaussian:0.5", "detector"])
def test_a_camera_below_the_board_loses_the_tag(observation):
    """The mirror image of a Set-A start through the board plane (looking up at it) projects
    every corner inside the image, mirrored; but it faces the board's back, so no corner is
    valid and the first step ends the episode in a feature loss, as a renderer would."""
    env = ServoEnv(1, "A", seed=0, observation=observation, max_lost_frames=1)
    env.reset()
    T = env.T_wc.copy()
    M, flip_x = np.diag([1.0, 1.0, -1.0]), np.diag([-1.0, 1.0, 1.0])  # keeps det R = +1
    T[0, :3, :3], T[0, :3, 3] = M @ T[0, :3, :3] @ flip_x, M @ T[0, :3, 3]
    P = env.camera.to_camera(env.board.corners, T)
    uv = env.camera.to_pixels(P[..., :2] / P[..., 2:])
    assert np.all(P[..., 2] > 0.1) and env.camera.in_image(uv, 0.0).all()  # only the side fails
    env.reset(episodes=SimpleNamespace(start=T, goal=env.T_wd))
    obs, info = env.step(np.zeros((1, 6)))
    assert info["feature_loss"][0] and not info["visible"][0] and not obs.valid[0].any()


def test_timeout_after_max_steps():
    env, _ = _env(max_steps=3)
    for _ in range(3):
        _, info = env.step(np.zeros((4, 6)))
    assert info["timeout"].all() and info["done"].all() and not info["feature_loss"].any()


def test_reset_mask_resamples_only_masked_envs():
    env, _ = _env()
    T_wc, T_wd = env.T_wc, env.T_wd
    env.reset(mask=np.array([False, True, False, False]))
    np.testing.assert_array_equal(env.T_wc[[0, 2, 3]], T_wc[[0, 2, 3]])
    np.testing.assert_array_equal(env.T_wd[[0, 2, 3]], T_wd[[0, 2, 3]])
    assert not np.allclose(env.T_wc[1], T_wc[1])


def test_reset_seed_and_episodes_reproduce_pairs():
    a, _ = _env(seed=3)
    b = ServoEnv(4, "A")
    b.reset(seed=3)
    np.testing.assert_array_equal(a.T_wc, b.T_wc)

    class Pairs:
        start, goal = a.T_wd, a.T_wc  # swapped on purpose

    c = ServoEnv(4, "A", seed=9)
    c.reset(episodes=Pairs)
    np.testing.assert_array_equal(c.T_wc, a.T_wd)
    np.testing.assert_array_equal(c.T_wd, a.T_wc)


def test_hard_turns_oversample_goals_turned_past_the_threshold():
    """hard_turns redraws a share of the goals until turned over HARD_TURN_DEG; at 0 it draws
    nothing extra, so every seeded run made before it exists gets the same episodes."""
    plain, _ = _env(B=600, sampling=("A", "B", "C"), seed=5)
    zero, _ = _env(B=600, sampling=("A", "B", "C"), seed=5, hard_turns=0.0)
    np.testing.assert_array_equal(plain.T_wd, zero.T_wd)
    hard, _ = _env(B=600, sampling=("A", "B", "C"), seed=5, hard_turns=0.5)
    np.testing.assert_array_equal(hard.T_wc, plain.T_wc)  # starts are the sets' own
    turned = [np.mean(pose_errors(e.T_wc, e.T_wd)[1] > HARD_TURN_DEG) for e in (plain, hard)]
    assert turned[0] < 0.3 and turned[1] > turned[0] + 0.25  # about 0.5 + 0.5 * natural
    for k, name in enumerate("ABC"):  # redrawn goals stay in their env's set
        z, s = hard.T_wd[k::3, 2, 3], SAMPLING_SETS[name]
        assert np.all((z >= s.h_min) & (z <= s.h_max))
    for bad in (-0.1, 1.0, float("nan"), "0.2", True):
        with pytest.raises(ValueError, match="hard_turns"):
            ServoEnv(2, hard_turns=bad)


def test_gaussian_observation_is_seeded_and_observe_draws_none():
    env, obs = _env(B=64, observation="gaussian:2:0")
    clean = env.camera.normalize(env.camera.project(env.board.corners, env.T_wc))
    err_px = (obs.current[:, -1] - clean) * env.camera.fx
    assert 1.7 < err_px.std() < 2.3 and abs(err_px.mean()) < 0.3
    np.testing.assert_array_equal(env.observe().current, obs.current)
    _, again = _env(B=64, observation="gaussian:2:0")
    np.testing.assert_array_equal(again.current, obs.current)
    np.testing.assert_allclose(
        obs.desired,
        env.camera.normalize(env.camera.project(env.board.corners, env.T_wd)),
        atol=1e-12,
    )  # goal std 0: exact


def test_cns_augmentation_jitters_and_swaps_a_share_of_the_current_corners():
    env = ServoEnv(64, "A", board="grid2x2", observation="cns", seed=0)
    obs = env.reset()
    clean = env.camera.normalize(env.camera.project(env.board.corners, env.T_wc))
    err_px = np.abs(obs.current[:, -1] - clean).max(axis=-1) * env.camera.fx
    inside = obs.valid & (err_px <= CNS_JITTER_PX)
    # one of 16 corners (int(0.1 x 16)) is an outlier per env; the rest jitter within 1.08 px
    assert np.all(obs.valid.sum(1) - inside.sum(1) == 1)
    assert err_px[obs.valid & ~inside].min() > CNS_JITTER_PX
    exact = ServoEnv(64, "A", board="grid2x2", seed=0).reset()
    np.testing.assert_array_equal(obs.valid, exact.valid)  # the in-view test is untouched
    np.testing.assert_allclose(obs.desired, exact.desired, atol=1e-12)  # the goal exact
    assert describe_observation("cns:0.5:0")["name"] == "cns:0.5:0"
    for bad in ("cns:-1", "cns:1:2", "cns:a", "cns:1:0.1:3"):
        with pytest.raises(ValueError, match="cns"):
            ServoEnv(2, observation=bad)


def test_gaussian_observation_perturbs_the_goal_by_default():
    env, obs = _env(B=64, observation="gaussian:2")
    clean = env.camera.normalize(env.camera.project(env.board.corners, env.T_wd))
    err_px = (obs.desired - clean) * env.camera.fx
    assert 1.7 < err_px.std() < 2.3


def test_deprecated_pixel_noise_maps_to_the_gaussian_model():
    with pytest.warns(DeprecationWarning, match="observation="):
        env = ServoEnv(2, "A", pixel_noise=0.5, seed=0)
    assert env.observation.spec == "gaussian:0.5:0"  # 0.1's behaviour: the goal stays exact
    obs = env.reset()
    clean = env.camera.normalize(env.camera.project(env.board.corners, env.T_wd))
    np.testing.assert_allclose(obs.desired, clean, atol=1e-12)
    with pytest.raises(ValueError, match="observation= alone"):
        ServoEnv(2, "A", pixel_noise=0.5, observation="detector")


def test_expert_chunk_is_the_expert_rolled_forward():
    env, _ = _env()
    chunk = env.expert_chunk(4)
    T_wc = env.T_wc
    np.testing.assert_allclose(chunk[:, 0], env.expert())
    np.testing.assert_array_equal(env.T_wc, T_wc)  # envs did not move
    for k in range(3):
        env.step(chunk[:, k])
        np.testing.assert_allclose(env.expert(), chunk[:, k + 1], atol=1e-12)


@pytest.mark.parametrize("sampling", ["A", "B", "C"])
def test_default_expert_converges_tightly(sampling):
    env, _ = _env(B=16, sampling=sampling)
    for _ in range(env.max_steps):
        _, info = env.step(env.expert())
    assert not info["feature_loss"].any()
    assert info["te"].max() < 1e-3 and info["re"].max() < 0.1


def test_multi_tag_board_has_sixteen_points():
    env, obs = _env(board="grid2x2", expert=Expert(law="paper"))
    assert obs.current.shape == (4, 1, 16, 2) and obs.valid.all()
    assert env.board == TagBoard.grid(2, 2, tag_size=0.09, gap=0.02)


def test_bad_input_raises_and_leaves_state_untouched():
    env, obs = _env()
    T = env.T_wc
    for bad, match in [
        (np.full((4, 6), np.nan), "NaN"),
        (np.zeros((4, 5)), r"\(4, 6\)"),
        (np.zeros((3, 6)), r"\(4, 6\)"),
    ]:
        bad = np.array(bad)
        if bad.shape == (4, 6):
            bad[1:] = 0.0
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    np.testing.assert_array_equal(env.T_wc, T)
    np.testing.assert_array_equal(env.observe().current, obs.current)
    assert np.all(env.steps == 0)
    with pytest.raises(ValueError, match="bool"):
        env.reset(mask=np.array([1, 0, 1, 0]))
    np.testing.assert_array_equal(env.T_wc, T)
    with pytest.raises(ValueError, match="A, B, C"):
        ServoEnv(2, "Z")
    with pytest.raises(ValueError, match="num_envs"):
        ServoEnv(0)
    with pytest.raises(ValueError, match="tag_size"):
        ServoEnv(2, board=TagBoard(tag_size=-0.1))
    with pytest.raises(RuntimeError, match="reset"):
        ServoEnv(2).step(np.zeros((2, 6)))


def test_import_sim_does_not_import_pybullet_or_cv2():
    code = (
        "import sys, diffhead.sim, diffhead.control, diffhead.bench; "
        "assert 'pybullet' not in sys.modules and 'cv2' not in sys.modules; "
        "assert 'matplotlib' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_rendered_mode_observes_detected_corners():
    pytest.importorskip("pybullet")
    pytest.importorskip("cv2")
    env = ServoEnv(2, "A", observation="rendered", seed=0)
    obs = env.reset()
    cam = env.camera
    assert obs.valid.all()
    px = cam.to_pixels(obs.current[:, -1])
    truth = cam.project(env.board.corners, env.T_wc)
    err = np.linalg.norm(px - truth, axis=-1)
    assert 0.0 < err.max() < 1.5  # detected (not projected), and close to the truth
    d_err = np.linalg.norm(
        cam.to_pixels(obs.desired) - cam.project(env.board.corners, env.T_wd), axis=-1
    )
    assert 0.0 < d_err.max() < 1.5
    # turn env 0 away from the board: undetected frames, then a feature loss
    xi = np.zeros((2, 6))
    xi[0, 3] = 1.5 / DT  # 1.5 rad about the camera x axis in one step
    obs, info = env.step(xi)
    assert not obs.valid[0].any() and obs.valid[1].all() and not info["done"][0]
    for _ in range(MAX_LOST_FRAMES - 1):
        obs, info = env.step(np.zeros((2, 6)))
    assert info["feature_loss"][0] and not info["feature_loss"][1]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"dt": 1e300}, r"dt must be a time in seconds in \(0, 1.0\]"),
        ({"dt": 0.0}, "dt must be"),
        ({"dt": -0.05}, "dt must be"),
        ({"dt": float("nan")}, "dt must be"),
        ({"dt": float("inf")}, "dt must be"),
        ({"dt": "0.05"}, "dt must be"),
        ({"dt": True}, "dt must be"),
        ({"num_envs": True}, r"num_envs must be an int in \[1, "),
        ({"num_envs": 2.0}, "num_envs must be an int"),
        ({"num_envs": 10**30}, "num_envs must be an int"),
        ({"n_obs": True}, "n_obs must be an int"),
        ({"max_steps": False}, "max_steps must be an int"),
        ({"max_lost_frames": 0}, "max_lost_frames must be an int"),
        ({"seed": -1}, r"seed must be an int in \[0, "),
        ({"seed": 1.5}, "seed must be an int"),
        ({"seed": True}, "seed must be an int"),
        ({"seed": 2**64}, "seed must be an int"),
        ({"seed": "3"}, "seed must be an int"),
    ],
)
def test_env_arguments_out_of_range_are_refused_naming_the_field(kwargs, match):
    args = {"num_envs": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        ServoEnv(args.pop("num_envs"), "A", **args)


def test_env_reset_seed_is_checked_and_numpy_integers_are_taken():
    env = ServoEnv(np.int64(2), "A", seed=np.uint32(3), max_steps=np.int32(10), dt=np.float32(0.05))
    assert env.num_envs == 2 and env.max_steps == 10
    for bad in (-1, 1.5, True, 2**63):
        with pytest.raises(ValueError, match="seed must be an int in"):
            env.reset(seed=bad)
    env.reset(seed=2**63 - 1)
    _, info = env.step(np.zeros((2, 6)))
    assert np.all(np.isfinite(info["te"]))
