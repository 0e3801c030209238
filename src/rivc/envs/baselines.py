"""Reference policies of the image tasks: uniformly random actions, and never moving.

A learned policy has to beat both to show it tracks the ball: on ``VisualServo-v0`` the ball
swings ±40 px about the camera's start, so standing still loses a lot but not everything;
random moves drift the frame away.
"""

from __future__ import annotations

import numpy as np

from rivc.envs.registry import make_env
from rivc.seeding import derive_seed, episode_seeds

STILL_ACTION: dict[str, int] = {"VisualServo-v0": 3, "PanTilt-v0": 8}
"""The action that does not move the camera, per task."""


def reference_returns(env_id: str, *, horizon: int, episodes: int = 20, seed: int = 0,
                      options=()) -> dict[str, dict[str, float]]:
    """Mean and std of the episode return of ``random`` and (where the task has one) ``still``
    over ``episodes`` episodes (reset seeds from the episode-seed rule, :mod:`rivc.seeding`)."""
    env = make_env(env_id, horizon=horizon, options=options)
    resets, action_seeds = episode_seeds(derive_seed(seed), episodes)
    rng = np.random.default_rng(action_seeds[0] if action_seeds else 0)
    out = {}
    policies = {"random": lambda: int(rng.integers(env.action_space.n))}
    if env_id in STILL_ACTION:
        policies["still"] = lambda: STILL_ACTION[env_id]
    for name, pick in policies.items():
        totals = []
        for s in resets:
            env.reset(seed=int(s))
            total, done = 0.0, False
            while not done:
                _, r, term, trunc, _ = env.step(pick())
                total += float(r)
                done = term or trunc
            totals.append(total)
        out[name] = {"mean": float(np.mean(totals)), "std": float(np.std(totals))}
    env.close()
    return out
