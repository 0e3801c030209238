"""``VisualServo-v0``: keep a ball in the middle of an 84×84 camera frame (paper §5.2).

The world is a grayscale strip ``field_width × frame_size`` pixels. A ball of radius
``ball_radius`` moves horizontally along the strip's middle row,

    x_ball(t) = field_width/2 + ball_amplitude · sin(2π·t/ball_period + ball_phase),

and the agent's camera frame — an ``frame_size × frame_size`` window of the strip centred at
``x_agent`` — moves by one of 7 actions ``(−4, −2, −1, 0, +1, +2, +4)`` px a step, clipped so
the window stays inside the strip. Reward ``−|x_agent − x_ball|`` (pixels), i.e.
``−|C_agent − C_target|``. Initial positions are fixed: the ball starts at the strip's centre
and the camera ``agent_offset`` px to its left; an episode lasts T = 50 steps.

Why 3 frames: with the defaults the ball's speed varies between 0 and
``2π·40/80 ≈ 3.1`` px a step and reverses every 40 steps, so where it is does not say where
it goes; the last 3 frames (the observation, oldest first) carry its velocity, and a policy
that moves toward where the ball *will* be loses less than one that chases where it *is*.
Colours: a white ball (255) on a black strip (0). Bias-free quantized layers read a uniform
grey background as a large constant input: with ``background=30`` the second convolution of
the quick preset's CNN saturates (every unit at 0 or 1 whatever the ball does), P is the
same for every frame and nothing is learned; on black only the units that see the ball are
active. The parameters are constructor arguments (``gym.make("VisualServo-v0",
ball_radius=4)``); docs/tasks.md has a picture.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from rivc.envs.checks import check, check_frame_args

ACTIONS_PX = (-4, -2, -1, 0, 1, 2, 4)
"""Camera moves of the 7 actions, in pixels (action 3 does not move)."""


def disc_image(xs: np.ndarray, ys: np.ndarray, cx: float, cy: float, radius: float,
               background: int, foreground: int) -> np.ndarray:
    """Grayscale image of a disc at ``(cx, cy)`` over pixel centres ``xs`` (columns) and ``ys``
    (rows): full ``foreground`` inside ``radius − ½``, ``background`` beyond ``radius + ½``, a
    linear ramp in between (so sub-pixel positions show). uint8."""
    d = np.hypot(xs[None, :] - cx, ys[:, None] - cy)
    cover = np.clip(radius + 0.5 - d, 0.0, 1.0)
    return np.rint(background + (foreground - background) * cover).astype(np.uint8)


class VisualServoEnv(gym.Env):
    """The visual-servo task; see the module docstring for the geometry."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        *,
        frame_size: int = 84,
        field_width: int = 252,
        ball_radius: float = 6.0,
        ball_amplitude: float = 40.0,
        ball_period: float = 80.0,
        ball_phase: float = 0.0,
        agent_offset: int = -20,
        background: int = 0,
        ball_intensity: int = 255,
        frames: int = 3,
        render_mode: str | None = None,
    ) -> None:
        check(isinstance(frame_size, int) and frame_size >= 8,
              f"frame_size must be an integer >= 8, got {frame_size!r}")
        check(isinstance(field_width, int) and field_width >= frame_size,
              f"field_width must be an integer >= frame_size ({frame_size}), got {field_width!r}")
        check(ball_radius > 0, f"ball_radius must be > 0, got {ball_radius!r}")
        check(ball_period > 0, f"ball_period must be > 0, got {ball_period!r}")
        check(0 <= ball_amplitude <= field_width / 2 - ball_radius,
              f"ball_amplitude must be in [0, field_width/2 − ball_radius], "
              f"got {ball_amplitude!r}")
        check_frame_args(background=background, ball_intensity=ball_intensity, frames=frames,
                         render_mode=render_mode)
        self.frame_size, self.field_width = frame_size, field_width
        self.ball_radius, self.ball_amplitude = float(ball_radius), float(ball_amplitude)
        self.ball_period, self.ball_phase = float(ball_period), float(ball_phase)
        self.background, self.ball_intensity = background, ball_intensity
        self.frames, self.render_mode = frames, render_mode
        self.half = frame_size // 2
        self.x_min, self.x_max = self.half, field_width - (frame_size - self.half)
        self.agent_start = int(np.clip(field_width // 2 + agent_offset, self.x_min, self.x_max))
        self.action_space = gym.spaces.Discrete(len(ACTIONS_PX))
        self.observation_space = gym.spaces.Box(0, 255, (frames, frame_size, frame_size), np.uint8)
        self._cols = np.arange(frame_size) + 0.5
        self.t, self.x_agent, self._stack = 0, self.agent_start, None

    # -- geometry -------------------------------------------------------------------------
    def ball_x(self, t: int) -> float:
        """The ball's centre (strip pixels) at step ``t``."""
        return self.field_width / 2 + self.ball_amplitude * math.sin(
            2 * math.pi * t / self.ball_period + self.ball_phase)

    def ball_in_frame(self) -> tuple[float, float]:
        """(column, row) of the ball's centre in the current camera frame."""
        return self.ball_x(self.t) - (self.x_agent - self.half), self.frame_size / 2

    def frame(self) -> np.ndarray:
        """The current camera frame ``[frame_size, frame_size]`` uint8."""
        cx, cy = self.ball_in_frame()
        return disc_image(self._cols, self._cols, cx, cy, self.ball_radius, self.background,
                          self.ball_intensity)

    def _obs(self) -> np.ndarray:
        return np.stack(self._stack)

    def _info(self) -> dict:
        return {"x_agent": self.x_agent, "x_ball": self.ball_x(self.t), "t": self.t}

    # -- gymnasium ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t, self.x_agent = 0, self.agent_start
        f = self.frame()
        self._stack = [f] * self.frames
        return self._obs(), self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in 0..{len(ACTIONS_PX) - 1}, "
                             f"got {action!r}")
        if self._stack is None:
            raise RuntimeError("call reset() before step()")
        self.x_agent = int(np.clip(self.x_agent + ACTIONS_PX[int(action)], self.x_min, self.x_max))
        self.t += 1
        self._stack = [*self._stack[1:], self.frame()]
        reward = -abs(self.x_agent - self.ball_x(self.t))
        return self._obs(), float(reward), False, False, self._info()

    def render(self):
        """RGB image of the whole strip with the camera frame outlined (``rgb_array``)."""
        if self.render_mode != "rgb_array":
            return None
        return self.render_strip()

    def render_strip(self) -> np.ndarray:
        """RGB ``[frame_size, field_width, 3]``: the strip, the camera window outlined in red."""
        ys = np.arange(self.frame_size) + 0.5
        xs = np.arange(self.field_width) + 0.5
        g = disc_image(xs, ys, self.ball_x(self.t), self.frame_size / 2, self.ball_radius,
                       self.background, self.ball_intensity)
        rgb = np.repeat(g[..., None], 3, axis=2)
        left, right = self.x_agent - self.half, self.x_agent - self.half + self.frame_size - 1
        rgb[:, [left, right]] = (255, 60, 60)
        rgb[[0, -1], left:right + 1] = (255, 60, 60)
        return rgb
