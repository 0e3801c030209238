"""``PanTilt-v0``: the paper's real-robot task in simulation (paper §5.3, docs/method.md §6).

Geometry (angles in degrees, x right, y up, z forward): a pinhole camera on a pan/tilt pair
sits at the origin. Its optical axis points along ``d(pan, tilt)``, where
``d(az, el) = (cos el · sin az, sin el, cos el · cos az)``; it sees ``image_size²`` pixels over
a horizontal field of view ``fov``, so the focal length is ``f = (size/2) / tan(fov/2)`` px. A
camera-frame direction ``(x, y, z)`` lands on pixel ``(u, v) = (c + f·x/z, c − f·y/z)``,
``c = size/2`` (pixel centres at half-integers, rows grow downwards). The ball is a sphere of
angular radius ``ball_radius`` in the direction ``d(φ1, φ2)`` given by the second pan/tilt
pair that carries it; its apparent size does not depend on where it is.

- Trajectories, ``t = k·dt`` after k steps (``dt`` = the control period, 0.2 s):
  ``figure8``: ``φ1 = 25·sin(ωt)``, ``φ2 = 15·sin(2ωt)``, ω = π/5 rad/s;
  ``random``: the ball sits on one of the 9 points ``{−25, 0, 25} × {−15, 0, 15}`` and hops to
  another one drawn at random every ``hop_steps`` steps (the env's seeded ``np_random``).
- Actions: 0..7 move the joints 4° toward N, NE, E, SE, S, SW, W, NW (N: tilt +4°, E: pan
  +4°; a diagonal moves both joints 4°), 8 stops. Joints are clipped to ``pan_limits`` and
  ``tilt_limits``.
- Reward: ``−min(f·tan θ, max_distance)``, θ the angle between the optical axis and the ball:
  the pixel distance between the image centre and the ball's projected centre (exactly
  ``f·tan θ`` for a pinhole), capped at ``max_distance`` px (84) when the ball is far off
  the image or behind the camera.
- Observation: the last 3 frames, uint8 ``(3, size, size)``, oldest first. T = 30.
- Nuisances like the real lab's, all off by default: ``clutter`` blobs fixed in the world
  (seen moving when the camera turns), ``lighting`` (a gain that drifts over each episode by
  up to ±lighting), ``noise`` (Gaussian sensor noise, std in grey levels).

``info`` carries ``pan``, ``tilt``, ``ball_az``, ``ball_el`` and ``ball_px`` (u, v) every step;
``rivc render`` plots them (the paper's Fig. 12).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from rivc.envs.checks import check, check_frame_args

COMPASS = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1), (0, 0))
"""(pan, tilt) direction of actions 0..8: N, NE, E, SE, S, SW, W, NW, stop."""

RANDOM_POINTS = tuple((az, el) for el in (15.0, 0.0, -15.0) for az in (-25.0, 0.0, 25.0))
"""The 9 targets of the ``random`` trajectory: 25° apart horizontally, 15° vertically."""


def direction(az_deg, el_deg) -> np.ndarray:
    """Unit vector(s) ``d(az, el)`` (x right, y up, z forward), last axis of size 3."""
    az, el = np.radians(az_deg), np.radians(el_deg)
    return np.stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)], axis=-1)


def camera_rotation(pan_deg: float, tilt_deg: float) -> np.ndarray:
    """``R`` with columns the camera's right, up and forward axes in the world: a camera-frame
    vector ``v`` points along ``R @ v``; ``R[:, 2] = d(pan, tilt)``."""
    p, t = math.radians(pan_deg), math.radians(tilt_deg)
    forward = direction(pan_deg, tilt_deg)
    right = np.array([math.cos(p), 0.0, -math.sin(p)])
    up = np.array([-math.sin(t) * math.sin(p), math.cos(t), -math.sin(t) * math.cos(p)])
    return np.stack([right, up, forward], axis=1)


class PanTiltEnv(gym.Env):
    """The pan/tilt ball-tracking task; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 5}

    def __init__(
        self,
        *,
        trajectory: str = "figure8",
        image_size: int = 84,
        fov: float = 60.0,
        ball_radius: float = 3.0,
        step_deg: float = 4.0,
        dt: float = 0.2,
        omega: float = math.pi / 5,
        amplitude: tuple[float, float] = (25.0, 15.0),
        hop_steps: int = 10,
        pan_limits: tuple[float, float] = (-60.0, 60.0),
        tilt_limits: tuple[float, float] = (-40.0, 40.0),
        start: tuple[float, float] = (0.0, 0.0),
        max_distance: float = 84.0,
        background: int = 0,
        ball_intensity: int = 255,
        clutter: int = 0,
        lighting: float = 0.0,
        noise: float = 0.0,
        frames: int = 3,
        render_mode: str | None = None,
    ) -> None:
        check(trajectory in ("figure8", "random"),
              f"trajectory must be 'figure8' or 'random', got {trajectory!r}")
        check(isinstance(image_size, int) and image_size >= 8,
              f"image_size must be an integer >= 8, got {image_size!r}")
        check(0 < fov < 180, f"fov must be in (0, 180) degrees, got {fov!r}")
        check(ball_radius > 0, f"ball_radius must be > 0 degrees, got {ball_radius!r}")
        check(dt > 0, f"dt (control period, s) must be > 0, got {dt!r}")
        check(isinstance(hop_steps, int) and hop_steps >= 1,
              f"hop_steps must be a positive integer, got {hop_steps!r}")
        for name, (lo, hi) in (("pan_limits", pan_limits), ("tilt_limits", tilt_limits)):
            check(lo < hi and -90 < lo and hi < 90, f"{name} must be lo < hi within (−90, 90), "
                                                    f"got {(lo, hi)!r}")
        check(isinstance(clutter, int) and clutter >= 0, f"clutter must be >= 0, got {clutter!r}")
        check(0 <= lighting < 1, f"lighting must be in [0, 1), got {lighting!r}")
        check(noise >= 0, f"noise must be >= 0, got {noise!r}")
        check_frame_args(background=background, ball_intensity=ball_intensity, frames=frames,
                         render_mode=render_mode)
        self.trajectory, self.size, self.fov = trajectory, image_size, float(fov)
        self.ball_radius, self.step_deg, self.dt = float(ball_radius), float(step_deg), float(dt)
        self.omega, self.amplitude, self.hop_steps = float(omega), tuple(amplitude), hop_steps
        self.pan_limits, self.tilt_limits = tuple(pan_limits), tuple(tilt_limits)
        self.start, self.max_distance = tuple(start), float(max_distance)
        self.background, self.ball_intensity = background, ball_intensity
        self.clutter, self.lighting, self.noise = clutter, float(lighting), float(noise)
        self.frames, self.render_mode = frames, render_mode
        self.focal = (image_size / 2) / math.tan(math.radians(fov) / 2)
        c = np.arange(image_size) + 0.5 - image_size / 2
        u, v = np.meshgrid(c, c)  # u: columns (right), v: rows (down)
        rays = np.stack([u, -v, np.full_like(u, self.focal)], axis=-1)
        self._rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)  # camera frame
        self.action_space = gym.spaces.Discrete(len(COMPASS))
        self.observation_space = gym.spaces.Box(0, 255, (frames, image_size, image_size),
                                                np.uint8)
        self.t, self.pan, self.tilt, self._stack = 0, *self.start, None
        self._blobs = np.zeros((0, 5))

    # -- geometry -------------------------------------------------------------------------
    def ball_angles(self, t: int) -> tuple[float, float]:
        """(φ1, φ2): the ball's azimuth and elevation after ``t`` steps."""
        if self.trajectory == "figure8":
            s = t * self.dt
            return (self.amplitude[0] * math.sin(self.omega * s),
                    self.amplitude[1] * math.sin(2 * self.omega * s))
        return RANDOM_POINTS[int(self._hops[(t // self.hop_steps) % len(self._hops)])]

    def ball_pixel(self) -> tuple[float, float] | None:
        """(u, v) of the ball's centre on the image plane (may lie outside it), or None when
        the ball is behind the camera."""
        v = camera_rotation(self.pan, self.tilt).T @ direction(*self.ball_angles(self.t))
        if v[2] <= 0:
            return None
        return (self.size / 2 + self.focal * v[0] / v[2], self.size / 2 - self.focal * v[1] / v[2])

    def distance_px(self) -> float:
        """``min(f·tan θ, max_distance)``: the ball's pixel distance from the image centre."""
        cos = float(direction(self.pan, self.tilt) @ direction(*self.ball_angles(self.t)))
        if cos <= 0:
            return self.max_distance
        return min(self.focal * math.sqrt(max(1 - cos * cos, 0.0)) / cos, self.max_distance)

    def frame(self) -> np.ndarray:
        """The current camera image ``[size, size]`` uint8."""
        world = self._rays @ camera_rotation(self.pan, self.tilt).T  # ray directions, world
        img = np.full((self.size, self.size), float(self.background))
        for az, el, radius, level, _ in self._blobs:
            img = _paint(img, world, direction(az, el), radius, level, self.size / self.fov)
        img = _paint(img, world, direction(*self.ball_angles(self.t)), self.ball_radius,
                     self.ball_intensity, self.size / self.fov)
        if self.lighting:
            img = img * (1 + self._light_amp * math.sin(2 * math.pi * self.t / 30 + self._light_ph))
        if self.noise:
            img = img + self.np_random.normal(0.0, self.noise, img.shape)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def _info(self) -> dict:
        az, el = self.ball_angles(self.t)
        return {"t": self.t, "time_s": self.t * self.dt, "pan": self.pan, "tilt": self.tilt,
                "ball_az": az, "ball_el": el, "ball_px": self.ball_pixel(),
                "distance_px": self.distance_px()}

    # -- gymnasium ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t, (self.pan, self.tilt) = 0, self.start
        rng = self.np_random
        # the random trajectory: a walk over the 9 points, never staying on the same one
        hops = [int(rng.integers(9))]
        for _ in range(64):
            hops.append(int((hops[-1] + rng.integers(1, 9)) % 9))
        self._hops = np.asarray(hops)
        if self.clutter:
            self._blobs = np.column_stack([
                rng.uniform(-70, 70, self.clutter), rng.uniform(-45, 45, self.clutter),
                rng.uniform(2, 8, self.clutter), rng.uniform(0, 160, self.clutter),
                np.zeros(self.clutter)])
        self._light_amp = float(rng.uniform(0, self.lighting)) if self.lighting else 0.0
        self._light_ph = float(rng.uniform(0, 2 * math.pi))
        f = self.frame()
        self._stack = [f] * self.frames
        return np.stack(self._stack), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in 0..{len(COMPASS) - 1}, got {action!r}")
        if self._stack is None:
            raise RuntimeError("call reset() before step()")
        dp, dt = COMPASS[int(action)]
        self.pan = float(np.clip(self.pan + dp * self.step_deg, *self.pan_limits))
        self.tilt = float(np.clip(self.tilt + dt * self.step_deg, *self.tilt_limits))
        self.t += 1
        self._stack = [*self._stack[1:], self.frame()]
        info = self._info()
        return np.stack(self._stack), -info["distance_px"], False, False, info

    def render(self):
        """The current camera image as RGB (``rgb_array``)."""
        if self.render_mode != "rgb_array":
            return None
        return np.repeat(self._stack[-1][..., None], 3, axis=2)


def _paint(img: np.ndarray, rays: np.ndarray, center: np.ndarray, radius_deg: float,
           level: float, px_per_deg: float) -> np.ndarray:
    """``img`` with a disc of angular radius ``radius_deg`` around ``center`` painted at
    ``level``, with a soft edge about one pixel wide."""
    ang = np.degrees(np.arccos(np.clip(rays @ center, -1.0, 1.0)))
    cover = np.clip((radius_deg - ang) * px_per_deg + 0.5, 0.0, 1.0)
    return img + (level - img) * cover
