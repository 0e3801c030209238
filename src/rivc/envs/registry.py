"""``make_env(env_id, horizon)``: a gymnasium environment capped at T steps (truncation).

Observations reach the network's first layer unquantized (docs/method.md §2), but the first layer's
weights are ``Q(W) ∈ [−1, 1]`` and ReLU^q clips at 1, so the input's scale sets how many
activation levels a state can reach. Tasks listed in :data:`OBS_SCALE` are divided by a fixed
per-dimension scale at the edge, before anything sees them (the transitions carry the scaled
values).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from rivc.task import parse_env_options

OBS_SCALE: dict[str, tuple[float, ...]] = {
    # cart position, cart velocity, pole angle, pole angular velocity: the termination bounds
    # (2.4 m, 12° = 0.2095 rad) and about the largest velocities seen in balanced play.
    "CartPole-v1": (2.4, 2.0, 0.2095, 2.0),
}


SPACES_TWIN: dict[str, str] = {"PanTiltRobot-v0": "PanTilt-v0"}
"""Tasks that drive hardware when made, and the simulated task with the same spaces: the
learner reads the spaces from the twin (it never opens a robot)."""


def make_env(env_id: str, *, horizon: int, scale_obs: bool = True,
             render_mode: str | None = None, options=()) -> gym.Env:
    """``gym.make(env_id)`` with its time limit set to ``horizon`` steps.

    CartPole-v1 with ``horizon = 100`` is the paper's task: +1 a step, 100 is the best total.
    With ``scale_obs`` the observation is divided by ``OBS_SCALE[env_id]`` when listed.
    ``options`` are constructor arguments of the environment, as ``KEY=VALUE`` strings
    (:func:`parse_env_options`) or a dict.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be a positive integer, got {horizon!r}")
    try:
        kw = dict(options) if isinstance(options, dict) else parse_env_options(options)
        if render_mode is not None:
            kw["render_mode"] = render_mode
        env = gym.make(env_id, max_episode_steps=horizon, **kw)
    except gym.error.Error as e:
        raise ValueError(f"unknown environment {env_id!r}: {e}") from None
    except TypeError as e:
        raise ValueError(f"environment options {options!r} not accepted by {env_id}: {e}") from None
    if scale_obs and env_id in OBS_SCALE:
        scale = np.asarray(OBS_SCALE[env_id], dtype=np.float32)
        space = env.observation_space
        env = gym.wrappers.TransformObservation(
            env, lambda o: (o / scale).astype(np.float32),
            gym.spaces.Box(space.low / scale, space.high / scale, dtype=np.float32),
        )
    return env
