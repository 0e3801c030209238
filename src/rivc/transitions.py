"""What crosses the seam upwards: transitions and the rollout of one policy version.

``(s, a, r, s', terminated, truncated, policy_version)`` per step (docs/method.md, Algorithm 1).
Both wings import this module; it imports neither.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

TRANSITION_FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")
"""The per-step arrays an edge sends (``policy_version`` is added by whoever receives them)."""

FIELD_DTYPES = {
    "actions": np.dtype(np.int64),
    "rewards": np.dtype(np.float32),
    "terminated": np.dtype(np.bool_),
    "truncated": np.dtype(np.bool_),
    "policy_version": np.dtype(np.int64),
}
"""Dtypes of the fields other than the observations (whose dtype is the task's)."""


@dataclass(frozen=True)
class Transitions:
    """A batch of ``(s, a, r, s', terminated, truncated, policy_version)``, as numpy arrays.

    ``terminated`` marks a true terminal state (no bootstrap); ``truncated`` a time limit
    (bootstrap through it).
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    policy_version: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.obs)
        for f in fields(self):
            if len(getattr(self, f.name)) != n:
                raise ValueError(f"Transitions.{f.name} has {len(getattr(self, f.name))} rows, "
                                 f"obs has {n}")

    def __len__(self) -> int:
        return len(self.obs)

    @staticmethod
    def concat(batches: list[Transitions]) -> Transitions:
        if not batches:
            raise ValueError("nothing to concatenate")
        return Transitions(
            **{f.name: np.concatenate([getattr(b, f.name) for b in batches])
               for f in fields(Transitions)}
        )

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class Rollout:
    """What an edge sends back for one policy: its transitions and per-episode totals."""

    transitions: Transitions
    episode_returns: list[float]
    episode_lengths: list[int]
    policy_version: int
