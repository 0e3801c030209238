"""``PanTiltRobot-v0``: the pan/tilt ball-tracking task on the real robot.

Same observation space (uint8 ``(3, 84, 84)``, the last 3 grey frames, oldest first), action
space (9: 4° toward N, NE, E, SE, S, SW, W, NW, stop; :data:`rivc.envs.pan_tilt.COMPASS`)
and horizon (T = 30, set at registration) as ``PanTilt-v0``; the robot and camera come from
a TOML config (``config=PATH``, see ``docs/robot.example.toml``).

A step: the agent's goal moves by the action (clamped to the joint limits), the target's
goal is the trajectory's next point (``PanTilt-v0``'s own figure-8 or random 9-point
definition, ``t = k·period_s``), both written in one GroupSyncWrite; the step then waits for
the control period's end, reads the four present positions (GroupSyncRead), grabs a frame
and finds the ball by colour.

Reward: ``−min(d, max_distance)``, ``d`` the pixel distance (in the 84×84 observation) between
the image centre and the centroid of the ball's pixels — the same definition as
``PanTilt-v0`` (its projected centre's distance, capped at 84 px). A frame without the ball
(fewer than ``ball.min_area_px`` pixels in the colour range) gets the bounded worst value
``−max_distance`` (−84), the value ``PanTilt-v0`` gives a ball far off the image.

Safety (docs/robot.md): every goal is clamped to the joint limits before it is written;
torque goes off on :meth:`close`, on any exception or KeyboardInterrupt inside
:meth:`step` / :meth:`reset` (the exception is re-raised), and at interpreter exit if the env
was never closed; a watchdog thread holds every servo where it is (goal = present position,
torque stays on so the camera does not drop) when :meth:`step` has not been called for
``control.watchdog_s`` seconds; a servo that does not answer raises
:class:`~rivc.envs.robot.servos.ServoError` naming its role and id.

``info`` carries ``t``, ``time_s``, ``pan``, ``tilt`` (present angles of the camera),
``ball_az``, ``ball_el`` (present angles of the target), ``ball_px`` (u, v in the 84×84
image, or None), ``distance_px``, ``goal_pan``, ``goal_tilt``, ``ball_area``, ``late_s``
(how far the step overran its period), ``clamped`` and ``watchdog_stops``.
"""

from __future__ import annotations

import threading
import time
import weakref
from pathlib import Path

import gymnasium as gym
import numpy as np

from rivc.envs.pan_tilt import COMPASS, PanTiltEnv
from rivc.envs.robot.camera import observe, open_camera
from rivc.envs.robot.config import ROLES, RobotConfig, load_config
from rivc.envs.robot.servos import ServoBus, ServoError

IMAGE_SIZE = 84
FRAMES = 3


def _shutdown(buses: list[ServoBus], camera, stop: threading.Event) -> None:
    """Stop the watchdog, torque off and close (the finalizer: runs at close() or at
    interpreter exit)."""
    stop.set()
    for bus in buses:
        bus.close(torque_off=True)
    if camera is not None:
        camera.close()


def open_buses(cfg: RobotConfig) -> tuple[list[ServoBus], dict[str, ServoBus]]:
    """One :class:`ServoBus` per serial port; ``{role: bus}``."""
    ports = {"agent": cfg.serial.port, "target": cfg.serial.target_port or cfg.serial.port}
    by_port: dict[str, list] = {}
    for g, a in ROLES:
        by_port.setdefault(ports[g], []).append(cfg.joint(g, a))
    buses: list[ServoBus] = []
    try:
        for port, joints in by_port.items():
            buses.append(ServoBus(port=port, baudrate=cfg.serial.baudrate, joints=joints,
                                  retries=cfg.serial.retries))
    except BaseException:
        for b in buses:
            b.close(torque_off=False)
        raise
    return buses, {j.role: b for b in buses for j in b.joints}


class PanTiltRobotEnv(gym.Env):
    """The real pan/tilt robot; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(self, *, config: str | Path | RobotConfig, trajectory: str | None = None,
                 render_mode: str | None = None) -> None:
        cfg = config if isinstance(config, RobotConfig) else load_config(config)
        if trajectory not in (None, "figure8", "random"):
            raise ValueError(f"trajectory must be 'figure8' or 'random', got {trajectory!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.cfg, self.render_mode = cfg, render_mode
        c, t = cfg.control, cfg.trajectory
        self.trajectory = PanTiltEnv(trajectory=trajectory or t.kind, dt=c.period_s,
                                     omega=t.omega, amplitude=t.amplitude,
                                     hop_steps=t.hop_steps)
        self.action_space = gym.spaces.Discrete(len(COMPASS))
        self.observation_space = gym.spaces.Box(0, 255, (FRAMES, IMAGE_SIZE, IMAGE_SIZE),
                                                np.uint8)
        self.joints = {j.role: j for j in cfg.joints.values()}
        self.camera = None
        self._stop = threading.Event()
        self.buses, self.bus_of = open_buses(cfg)
        self._finalizer = weakref.finalize(self, _shutdown, self.buses, None, self._stop)
        try:
            for role, j in self.joints.items():
                self.bus_of[role].ping(j)
            for role, j in self.joints.items():
                self.bus_of[role].setup(j, c.profile_velocity)
            self.camera = open_camera(cfg.camera)
        except BaseException:
            self._finalizer()
            raise
        self._finalizer.detach()
        self._finalizer = weakref.finalize(self, _shutdown, self.buses, self.camera, self._stop)
        self.torque_on = False
        self.k, self._stack, self._frame_bgr = 0, None, None
        self.goal = {"agent pan": 0.0, "agent tilt": 0.0}
        self.watchdog_stops, self.late_s = 0, 0.0
        self.watchdog_error: BaseException | None = None
        self._last = time.monotonic()
        self._held = True
        self._watchdog = threading.Thread(target=self._watch, name="robot-watchdog",
                                          daemon=True)
        self._watchdog.start()

    # -- servos ---------------------------------------------------------------------------------
    def _torque(self, on: bool) -> None:
        for role, j in self.joints.items():
            self.bus_of[role].torque(j, on)
        self.torque_on = on

    def emergency_stop(self) -> list[str]:
        """Torque off every servo (best effort); the servos that could not be reached."""
        failures = []
        for bus in self.buses:
            bus.recover()
        for role, j in self.joints.items():
            try:
                self.bus_of[role].torque(j, False)
            except Exception as e:
                failures.append(str(e))
        self.torque_on = False
        return failures

    def _write_goals(self, goals: dict[str, float]) -> None:
        for bus in self.buses:
            bus.write_goals({r: g for r, g in goals.items() if self.bus_of[r] is bus})

    def read_angles(self) -> dict[str, float]:
        """Present angles (degrees from centre) of the four joints, ``{role: degrees}``."""
        out = {}
        for bus in self.buses:
            ticks = bus.read_positions()
            out.update({r: self.joints[r].angle(v) for r, v in ticks.items()})
        return out

    def _settle(self, goals: dict[str, float]) -> dict[str, float]:
        c = self.cfg.control
        deadline = time.monotonic() + c.reset_timeout_s
        while True:
            self._last = time.monotonic()
            angles = self.read_angles()
            off = {r: abs(angles[r] - self._clamped(r, g)) for r, g in goals.items()}
            if max(off.values()) <= c.settle_tolerance_deg:
                return angles
            if time.monotonic() > deadline:
                role = max(off, key=off.get)
                j = self.joints[role]
                raise ServoError(f"{role}, id {j.id} did not reach its start within "
                                 f"{c.reset_timeout_s} s (still {off[role]:.1f}° away; is it "
                                 f"blocked, or is control.settle_tolerance_deg too small?)")
            time.sleep(min(0.01, c.period_s))

    def _clamped(self, role: str, angle: float) -> float:
        lo, hi = self.joints[role].limits_deg
        return min(max(angle, lo), hi)

    # -- the watchdog -----------------------------------------------------------------------------
    def _watch(self) -> None:
        limit = self.cfg.control.watchdog_s
        while not self._stop.wait(min(limit / 4, 0.05)):
            if self._held or not self.torque_on or time.monotonic() - self._last < limit:
                continue
            if not all(b.is_open for b in self.buses):
                return
            try:
                for bus in self.buses:
                    bus.write_goal_ticks(bus.read_positions())
                self.watchdog_stops += 1
                self._held = True
            except Exception as e:
                self.watchdog_error = e
                self.emergency_stop()
                self._held = True

    # -- frames ---------------------------------------------------------------------------------
    def _observe(self, angles: dict[str, float]) -> dict:
        self._frame_bgr = self.camera.read(angles)
        return observe(self._frame_bgr, self.cfg.ball, IMAGE_SIZE)

    def _info(self, angles: dict[str, float], seen: dict) -> dict:
        return {"t": self.k, "time_s": self.k * self.cfg.control.period_s,
                "pan": angles["agent pan"], "tilt": angles["agent tilt"],
                "ball_az": angles["target pan"], "ball_el": angles["target tilt"],
                "ball_px": seen["ball_px"], "distance_px": float(seen["distance_px"]),
                "goal_pan": self.goal["agent pan"], "goal_tilt": self.goal["agent tilt"],
                "ball_area": seen["area"], "late_s": self.late_s,
                "clamped": sum(b.clamped for b in self.buses),
                "watchdog_stops": self.watchdog_stops}

    # -- gymnasium ------------------------------------------------------------------------------
    def _guarded(self, fn, *args):
        try:
            return fn(*args)
        except BaseException:
            self.emergency_stop()
            raise

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self._guarded(self._reset)

    def _reset(self):
        self._last = time.monotonic()
        self.trajectory.reset(seed=int(self.np_random.integers(2**31)))
        if not self.torque_on:
            self._torque(True)
        pan, tilt = self.cfg.control.start_deg
        self.goal = {"agent pan": self._clamped("agent pan", pan),
                     "agent tilt": self._clamped("agent tilt", tilt)}
        az, el = self.trajectory.ball_angles(0)
        goals = {**self.goal, "target pan": az, "target tilt": el}
        self._write_goals(goals)
        self._held = False
        angles = self._settle(goals)
        self.k, self.late_s = 0, 0.0
        self._t0 = time.monotonic()
        seen = self._observe(angles)
        self._stack = [seen["frame"]] * FRAMES
        self._last = time.monotonic()
        return np.stack(self._stack), self._info(angles, seen)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in 0..{len(COMPASS) - 1}, got {action!r}")
        if self._stack is None:
            raise RuntimeError("call reset() before step()")
        return self._guarded(self._step, int(action))

    def _step(self, action: int):
        self._last = time.monotonic()
        if not self.torque_on:
            self._torque(True)
        dp, dt = COMPASS[action]
        step = self.cfg.control.step_deg
        self.goal = {"agent pan": self._clamped("agent pan", self.goal["agent pan"] + dp * step),
                     "agent tilt": self._clamped("agent tilt",
                                                 self.goal["agent tilt"] + dt * step)}
        self.k += 1
        az, el = self.trajectory.ball_angles(self.k)
        self._write_goals({**self.goal, "target pan": az, "target tilt": el})
        self._held = False
        wait = self._t0 + self.k * self.cfg.control.period_s - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        self.late_s = max(-wait, 0.0)
        angles = self.read_angles()
        seen = self._observe(angles)
        self._stack = [*self._stack[1:], seen["frame"]]
        self._last = time.monotonic()
        return (np.stack(self._stack), -float(seen["distance_px"]), False, False,
                self._info(angles, seen))

    def render(self):
        """The last captured frame as RGB (``rgb_array``)."""
        if self.render_mode != "rgb_array" or self._frame_bgr is None:
            return None
        return np.ascontiguousarray(self._frame_bgr[..., ::-1])

    def close(self) -> None:
        """Stop the watchdog, torque off every servo, close the ports and the camera."""
        if getattr(self, "_stop", None) is not None:
            self._stop.set()
            if self._watchdog.is_alive() and self._watchdog is not threading.current_thread():
                self._watchdog.join(timeout=1)
        if getattr(self, "_finalizer", None) is not None:
            self._finalizer()
        self.torque_on = False
        super().close()
