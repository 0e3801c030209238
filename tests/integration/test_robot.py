"""PanTiltRobot-v0 against emulated XM430 servos on a pty, through the real dynamixel_sdk."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sdk = pytest.importorskip("dynamixel_sdk")
cv2 = pytest.importorskip("cv2")

from rivc.envs import make_env  # noqa: E402
from rivc.envs.pan_tilt import PanTiltEnv  # noqa: E402
from rivc.envs.robot import bench  # noqa: E402
from rivc.envs.robot.config import load_config  # noqa: E402
from rivc.envs.robot.emulator import ServoEmulator  # noqa: E402
from rivc.envs.robot.env import PanTiltRobotEnv  # noqa: E402
from rivc.envs.robot.servos import ServoError  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "robot.example.toml"
IDS = (1, 2, 3, 4)
ORANGE = np.array([0, 128, 255], np.float32) / 255


def write_config(path: Path, port: str, **replace) -> Path:
    """The example config on ``port``, with the emulated 84×84 camera and a 0.02 s period."""
    text = EXAMPLE.read_text().replace('"/dev/ttyUSB0"', f'"{port}"')
    subs = {'source = "opencv"': 'source = "emulator"', "width = 640": "width = 84",
            "height = 480": "height = 84", "period_s = 0.2": "period_s = 0.02",
            "watchdog_s = 1.0": "watchdog_s = 0.3", **replace}
    for old, new in subs.items():
        assert old in text, old
        text = text.replace(old, new)
    path.write_text(text)
    return path


@pytest.fixture
def emu():
    with ServoEmulator(ids=IDS) as e:
        yield e


@pytest.fixture
def config(emu, tmp_path):
    return write_config(tmp_path / "robot.toml", emu.port)


def torque(emu):
    return {i: emu.servos[i].get("torque_enable", 1) for i in IDS}


def test_an_episode_matches_the_simulated_task(config, emu):
    env = make_env("PanTiltRobot-v0", horizon=30, options=[f"config={config}"])
    sim = make_env("PanTilt-v0", horizon=30, options=["dt=0.02"])
    assert env.observation_space == sim.observation_space
    assert env.action_space == sim.action_space
    obs, info = env.reset(seed=0)
    sim.reset(seed=0)
    assert obs.shape == (3, 84, 84) and obs.dtype == np.uint8 and info["ball_px"] is not None
    assert torque(emu) == dict.fromkeys(IDS, 1)
    rewards, sim_rewards, steps, truncated = [], [], 0, False
    while not truncated:
        obs, r, terminated, truncated, info = env.step(8)  # stand still: the ball runs away
        rewards.append(r)
        sim_rewards.append(sim.step(8)[1])
        steps += 1
        assert obs.shape == (3, 84, 84) and obs.dtype == np.uint8 and not terminated
    assert steps == 30 and info["time_s"] == pytest.approx(0.6)
    assert info["late_s"] < 0.02
    assert np.allclose(rewards, sim_rewards, atol=1.0), (rewards, sim_rewards)
    env.reset(seed=1)
    moved = [env.step(a) for a in (2, 2, 0, 0)]  # E, E, N, N
    last = moved[-1][4]
    assert last["goal_pan"] == 8.0 and last["goal_tilt"] == 8.0
    # the step's own readings: on the way or there (pan has moved for three steps)
    assert 0.0 < last["pan"] <= 8.2 and -0.2 <= last["tilt"] <= 8.2, last
    # The servos arrive in real time (4° is 15 ms at top speed); a loaded machine can read them
    # on the way, so wait for them here (well inside the 0.3 s watchdog) rather than assume.
    deadline, angles = time.monotonic() + 0.2, env.unwrapped.read_angles()
    while time.monotonic() < deadline and not (
            abs(angles["agent pan"] - 8.0) < 0.2 and abs(angles["agent tilt"] - 8.0) < 0.2):
        time.sleep(0.005)
        angles = env.unwrapped.read_angles()
    assert abs(angles["agent pan"] - 8.0) < 0.2 and abs(angles["agent tilt"] - 8.0) < 0.2, angles
    assert all(-84.0 <= m[1] <= 0.0 for m in moved)
    env.close()
    assert torque(emu) == dict.fromkeys(IDS, 0)
    print("rewards, robot:", [round(r, 1) for r in rewards])


def test_opencv_reads_a_real_video_file(emu, tmp_path):
    """A 160×120 MJPG video of the figure-8 as the centred camera sees it; the env reads it
    through cv2.VideoCapture like a device, while the agent stands still."""
    path = str(tmp_path / "ball.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 50, (160, 160))
    sim = PanTiltEnv(image_size=160, dt=0.02)
    sim.reset(seed=0)
    expected = []
    for k in range(31):
        sim.t = k
        writer.write(np.rint(sim.frame()[..., None] * ORANGE).astype(np.uint8))
        expected.append(sim.distance_px() * 84 / 160)
    writer.release()
    cfg = write_config(tmp_path / "file.toml", emu.port, **{
        'source = "opencv"': 'source = "opencv"', "device = 0": f'device = "{path}"',
        "width = 640": "width = 160", "height = 480": "height = 160"})
    env = PanTiltRobotEnv(config=cfg)
    obs, info = env.reset(seed=0)
    distances = [info["distance_px"]]
    for _ in range(30):
        obs, r, *_, info = env.step(8)
        distances.append(-r)
    assert obs.shape == (3, 84, 84) and obs.dtype == np.uint8
    assert np.allclose(distances, expected, atol=1.0), (distances, expected)
    env.close()


def test_a_servo_that_does_not_answer_is_named(config, emu):
    emu.silence(3)
    with pytest.raises(ServoError, match=r"target pan, id 3 .* did not answer a ping"):
        PanTiltRobotEnv(config=config)
    assert torque(emu)[1] == 0  # the others were left without torque
    emu.silence(3, False)
    env = PanTiltRobotEnv(config=config)
    env.reset(seed=0)
    env.step(0)
    emu.silence(2)
    with pytest.raises(ServoError, match=r"agent tilt, id 2 .* did not answer a ping"):
        env.step(0)
    assert {i: t for i, t in torque(emu).items() if i != 2} == {1: 0, 3: 0, 4: 0}
    env.close()


def test_goals_are_clamped_to_the_joint_limits(config, emu):
    env = PanTiltRobotEnv(config=config)
    env.reset(seed=0)
    for _ in range(20):  # 80° of E and NE: beyond the 60° / 40° limits
        *_, info = env.step(1)
    assert info["goal_pan"] == 60.0 and info["goal_tilt"] == 40.0
    hi_pan = env.joints["agent pan"].tick_limits()[1]
    hi_tilt = env.joints["agent tilt"].tick_limits()[1]
    assert emu.servos[1].get("goal_position") == hi_pan == 2048 + round(60 / 0.087890625)
    assert emu.servos[2].get("goal_position") == hi_tilt
    assert env.bus_of["agent pan"].write_goals({"agent pan": 500.0}) == {"agent pan": hi_pan}
    assert env.bus_of["agent pan"].clamped >= 1
    env.close()


@pytest.mark.parametrize("error", [RuntimeError("camera unplugged"), KeyboardInterrupt()])
def test_torque_goes_off_on_an_exception_inside_step(config, emu, error):
    env = PanTiltRobotEnv(config=config)
    env.reset(seed=0)
    env.step(2)

    def broken(angles):
        raise error

    env.camera.read = broken
    with pytest.raises(type(error)):
        env.step(2)
    assert torque(emu) == dict.fromkeys(IDS, 0)
    env.close()


def test_torque_goes_off_after_a_transaction_cut_short(config, emu):
    """Ctrl-C in the middle of a servo read leaves the SDK's port marked busy; the stop must
    still reach every servo."""
    env = PanTiltRobotEnv(config=config)
    env.reset(seed=0)
    for bus in env.buses:
        bus.port.is_using = True  # what an interrupted txRxPacket leaves behind
    env.emergency_stop()
    assert torque(emu) == dict.fromkeys(IDS, 0)
    env.close()


def test_an_unplugged_adapter_is_a_servo_error_that_names_the_port(config, emu):
    """The pty going away mid-run is what pulling the USB adapter does: pyserial lets
    ``termios.error`` through the SDK. step() must say which port failed and turn the torque
    off, the watchdog must live on (and record nothing but a servo error), and close() must
    not raise."""
    env = PanTiltRobotEnv(config=config)
    env.reset(seed=0)
    env.step(2)
    emu.stop()
    with pytest.raises(ServoError, match=rf"servo port {emu.port} failed: .*unplugged"):
        for _ in range(3):
            env.step(2)
    assert not env.torque_on
    time.sleep(0.4)  # past the 0.3 s watchdog
    assert env._watchdog.is_alive()
    assert env.watchdog_error is None or isinstance(env.watchdog_error, ServoError)
    env.close()


def test_ctrl_c_in_a_real_process_turns_the_torque_off(config, emu):
    # a shell that starts jobs in the background hands them SIGINT ignored; Ctrl-C at a
    # terminal is what this test is about, so the child restores Python's own handler
    script = ("import signal, sys, time\n"
              "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
              "from rivc.envs.robot.env import PanTiltRobotEnv\n"
              "env = PanTiltRobotEnv(config=sys.argv[1])\n"
              "env.reset(seed=0)\n"
              "print('stepping', flush=True)\n"
              "while True:\n"
              "    env.step(2)\n")
    proc = subprocess.Popen([sys.executable, "-c", script, str(config)], stdout=subprocess.PIPE,
                            text=True)
    assert proc.stdout.readline().strip() == "stepping"
    time.sleep(0.3)
    assert torque(emu) == dict.fromkeys(IDS, 1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) != 0
    assert torque(emu) == dict.fromkeys(IDS, 0)


def test_the_watchdog_holds_the_servos_when_step_stops_coming(emu, tmp_path):
    cfg = write_config(tmp_path / "slow.toml", emu.port,
                       **{"profile_velocity = 0": "profile_velocity = 20"})  # 27°/s
    env = PanTiltRobotEnv(config=cfg)
    env.reset(seed=0)
    for _ in range(5):
        env.step(2)  # goal 20° east, the servo a few degrees behind
    assert emu.servos[1].get("goal_position") - emu.angle_ticks(1) > 100
    time.sleep(0.3 + 0.25)
    assert env.watchdog_stops == 1
    held = emu.angle_ticks(1)
    assert abs(emu.servos[1].get("goal_position") - held) <= 2
    time.sleep(0.2)
    assert abs(emu.angle_ticks(1) - held) <= 2  # stopped, and torque still on
    assert torque(emu) == dict.fromkeys(IDS, 1)
    *_, info = env.step(8)
    assert info["watchdog_stops"] == 1
    env.close()


def test_bench_check_and_calibrate(config, emu, tmp_path):
    lines = []
    res = bench.check(config, image=tmp_path / "check.png", print_fn=lines.append)
    assert set(res["servos"]) == {"agent pan", "agent tilt", "target pan", "target tilt"}
    assert res["servos"]["agent pan"]["model"] == 1020 and res["ball_px"] == (42.0, 42.0)
    assert cv2.imread(res["image"]).shape == (84, 84, 3) and "agent pan" in lines[0]
    with emu.lock:
        emu.servos[3].position = 2148.0  # the target's pan stands 100 ticks off
    out = bench.calibrate(config, out=tmp_path / "calibrated.toml", radius=2,
                          print_fn=lines.append)
    cfg = load_config(out)
    assert cfg.joint("target", "pan").centre == 2148 and cfg.joint("agent", "pan").centre == 2048
    assert cfg.joint("agent", "pan").limits_deg == (-60.0, 60.0)
    h_lo, h_hi = cfg.ball.hsv_low[0], cfg.ball.hsv_high[0]
    hue = cv2.cvtColor(np.uint8([[[0, 128, 255]]]), cv2.COLOR_BGR2HSV)[0, 0, 0]
    assert h_lo <= hue <= h_hi and cfg.ball.hsv_low[1] > 50


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_rivc_edge_runs_an_episode_for_a_real_learner(config, emu, tmp_path):
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    robot = ["--env", "PanTiltRobot-v0", "--env-options", f"config={config}"]
    log = open(tmp_path / "serve.log", "w")
    serve = subprocess.Popen(
        [sys.executable, "-m", "rivc.cli", "serve", "--bind", f"tcp://127.0.0.1:{port}",
         "--edges", "1", "--preset", "pan-tilt-quick", *robot, "--iterations", "1",
         "--episodes", "1", "--epochs", "1", "--out", str(tmp_path / "run")],
        stdout=log, stderr=subprocess.STDOUT, env=env)
    edge = subprocess.Popen(
        [sys.executable, "-m", "rivc.cli", "edge", "--connect", f"tcp://127.0.0.1:{port}",
         *robot, "--horizon", "30", "--edge-id", "robot", "--timeout", "5", "--give-up", "8"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        assert serve.wait(timeout=120) == 0, (tmp_path / "serve.log").read_text()
        out, _ = edge.communicate(timeout=60)
    finally:
        for p in (serve, edge):
            if p.poll() is None:
                p.kill()
    assert edge.returncode == 0, out
    assert "connected" in out
    metrics = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert len(metrics) == 1 and '"samples": 30' in metrics[0]
    assert torque(emu) == dict.fromkeys(IDS, 0)  # the edge process's exit turned it off
