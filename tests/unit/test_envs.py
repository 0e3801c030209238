import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import rivc  # noqa: F401  (registers the tasks)
from rivc.envs.pan_tilt import COMPASS, RANDOM_POINTS, PanTiltEnv
from rivc.envs.visual_servo import ACTIONS_PX, VisualServoEnv


@pytest.mark.parametrize("env_id,horizon,n_actions", [("VisualServo-v0", 50, 7),
                                                      ("PanTilt-v0", 30, 9)])
def test_registered_and_gymnasium_checker_passes(env_id, horizon, n_actions):
    env = gym.make(env_id)
    assert env.spec.max_episode_steps == horizon
    assert env.action_space.n == n_actions
    assert env.observation_space == gym.spaces.Box(0, 255, (3, 84, 84), np.uint8)
    check_env(env.unwrapped, skip_render_check=False)
    env.close()


def rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out, rewards = [obs], []
    for a in actions:
        obs, r, *_ = env.step(a)
        out.append(obs)
        rewards.append(r)
    return np.stack(out), rewards


@pytest.mark.parametrize("make", [
    lambda: VisualServoEnv(),
    lambda: PanTiltEnv(trajectory="random", hop_steps=3, clutter=5, lighting=0.3, noise=4.0),
])
def test_seeding_makes_episodes_reproducible(make):
    actions = np.random.default_rng(0).integers(0, make().action_space.n, 20)
    a, ra = rollout(make(), 7, actions)
    b, rb = rollout(make(), 7, actions)
    assert np.array_equal(a, b) and ra == rb


def test_pan_tilt_seed_changes_the_random_trajectory_and_nuisances():
    env = PanTiltEnv(trajectory="random", hop_steps=1, noise=4.0)
    a, _ = rollout(env, 1, [8] * 10)
    b, _ = rollout(env, 2, [8] * 10)
    assert not np.array_equal(a, b)


def test_visual_servo_actions_move_the_frame_and_clip_at_the_field():
    env = VisualServoEnv(field_width=200, frame_size=84)
    for a, px in enumerate(ACTIONS_PX):
        env.reset()
        x0 = env.x_agent
        env.step(a)
        assert env.x_agent == x0 + px
    env.reset()
    for _ in range(60):
        env.step(0)  # −4 px a step
    assert env.x_agent == 42  # the frame's left edge at the field's left edge
    for _ in range(60):
        env.step(6)
    assert env.x_agent == 200 - 42


def test_visual_servo_reward_and_ball_position_from_the_geometry():
    env = VisualServoEnv(agent_offset=-10)
    env.reset()
    for t in range(1, 30):
        _, r, *_ = env.step(4)  # +1 px a step
        x_agent = 126 - 10 + t
        x_ball = 126 + 40 * math.sin(2 * math.pi * t / 80)  # the documented motion
        assert r == pytest.approx(-abs(x_agent - x_ball), abs=1e-9)
        frame = env.frame().astype(np.float64) - env.background
        if frame.max() < 200 or frame[:, [0, -1]].any():  # ball (partly) out of the frame
            continue
        cols = np.arange(84) + 0.5
        centroid = (frame.sum(0) * cols).sum() / frame.sum()
        assert centroid == pytest.approx(x_ball - (x_agent - 42), abs=0.05)
        assert np.argmax(frame.sum(1)) in (41, 42)  # the middle row


def test_visual_servo_observation_stacks_the_last_three_frames():
    env = VisualServoEnv()
    obs, _ = env.reset()
    assert np.array_equal(obs[0], obs[2])  # the first frame three times
    frames = [obs[2]]
    for _ in range(3):
        obs, *_ = env.step(3)
        frames.append(obs[2])
    assert np.array_equal(obs, np.stack(frames[-3:]))


def project(pan, tilt, az, el, f, size=84):
    """Pinhole projection written independently: rotate the world by −pan about the vertical
    axis, then by −tilt about the camera's horizontal axis."""
    x, y, z = (math.cos(math.radians(el)) * math.sin(math.radians(az)),
               math.sin(math.radians(el)),
               math.cos(math.radians(el)) * math.cos(math.radians(az)))
    p, t = math.radians(pan), math.radians(tilt)
    x, z = x * math.cos(p) - z * math.sin(p), x * math.sin(p) + z * math.cos(p)
    y, z = y * math.cos(t) - z * math.sin(t), y * math.sin(t) + z * math.cos(t)
    return size / 2 + f * x / z, size / 2 - f * y / z


def test_pan_tilt_ball_is_drawn_where_the_geometry_puts_it_and_reward_is_its_distance():
    env = PanTiltEnv(trajectory="figure8", ball_radius=3.0)
    f = 42 / math.tan(math.radians(30))
    env.reset()
    seen = 0
    for action in (2, 2, 1, 0, 8, 5, 6, 3, 4, 7, 8, 8):
        _, r, *_ = env.step(action)
        az, el = env.ball_angles(env.t)
        u, v = project(env.pan, env.tilt, az, el, f)
        assert env.ball_pixel() == pytest.approx((u, v), abs=1e-9)
        assert r == pytest.approx(-min(math.hypot(u - 42, v - 42), 84.0), abs=1e-9)
        img = env.frame().astype(np.float64) - env.background
        if not (8 < u < 76 and 8 < v < 76):
            continue
        seen += 1
        cols = np.arange(84) + 0.5
        w = img.sum()
        assert (img.sum(0) * cols).sum() / w == pytest.approx(u, abs=0.35)
        assert (img.sum(1) * cols).sum() / w == pytest.approx(v, abs=0.35)
    assert seen >= 6


def test_pan_tilt_reward_caps_when_the_ball_is_behind():
    env = PanTiltEnv(pan_limits=(-89, 89))
    env.reset()
    env.pan = 89.0
    env.tilt = 0.0
    env.t = 8  # ball at az = 25·sin(0.32π) ≈ 21.3°: 68° off the axis, far outside the image
    assert env.distance_px() == 84.0 and env.ball_pixel()[0] < 0


def test_pan_tilt_actions_move_joints_by_four_degrees_and_clip():
    env = PanTiltEnv(pan_limits=(-10, 10), tilt_limits=(-6, 6))
    for a, (dp, dt) in enumerate(COMPASS):
        env.reset()
        env.step(a)
        assert (env.pan, env.tilt) == (4.0 * dp, 4.0 * dt)
    env.reset()
    for _ in range(5):
        env.step(1)  # NE
    assert (env.pan, env.tilt) == (10.0, 6.0)


def test_figure8_follows_the_formula_at_the_control_period():
    env = PanTiltEnv(trajectory="figure8", dt=0.2)
    env.reset()
    for k in range(1, 31):
        _, _, _, _, info = env.step(8)
        s = 0.2 * k
        assert info["ball_az"] == pytest.approx(25 * math.sin(math.pi / 5 * s), abs=1e-12)
        assert info["ball_el"] == pytest.approx(15 * math.sin(2 * math.pi / 5 * s), abs=1e-12)


def test_random_trajectory_hops_between_the_nine_points():
    env = PanTiltEnv(trajectory="random", hop_steps=2)
    env.reset(seed=3)
    seen = [env.ball_angles(t) for t in range(30)]
    assert all(p in RANDOM_POINTS for p in seen)
    assert all(seen[2 * i] == seen[2 * i + 1] for i in range(15))
    assert all(seen[2 * i] != seen[2 * i + 2] for i in range(14))


@pytest.mark.parametrize("make,match", [
    (lambda: VisualServoEnv(field_width=50), "field_width must be"),
    (lambda: VisualServoEnv(ball_radius=0), "ball_radius must be"),
    (lambda: PanTiltEnv(trajectory="circle"), "trajectory must be 'figure8' or 'random'"),
    (lambda: PanTiltEnv(fov=200), "fov must be"),
    (lambda: PanTiltEnv(lighting=1.5), "lighting must be"),
])
def test_bad_parameters_are_named(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_action_is_refused():
    env = VisualServoEnv()
    env.reset()
    with pytest.raises(ValueError, match="action must be an integer in 0..6"):
        env.step(7)


def test_reference_returns_of_standing_still_by_hand():
    from rivc.envs.baselines import reference_returns

    ref = reference_returns("VisualServo-v0", horizon=50, episodes=3)
    by_hand = -sum(abs(106 - (126 + 40 * math.sin(2 * math.pi * t / 80))) for t in range(1, 51))
    assert ref["still"]["mean"] == pytest.approx(by_hand, abs=1e-9) and ref["still"]["std"] < 1e-9
    assert ref["random"]["mean"] < 0
