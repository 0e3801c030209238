"""Episodes with any policy, several environments in lockstep (one batched policy call a step).

The one place where an environment is stepped; the in-process collector
(:mod:`rivc.runtime.collector`) and the networked edge (:mod:`rivc.runtime.edge`) both use it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import gymnasium as gym
import numpy as np

from rivc.transitions import TRANSITION_FIELDS, Rollout, Transitions

ActFn = Callable[[np.ndarray, list[int]], np.ndarray]
"""Maps a batch of observations ``[M, ...]`` and the index of the episode each row belongs to
(in ``seeds``) to a batch of integer actions ``[M]``."""


def run_episodes(
    envs: Sequence[gym.Env],
    act: ActFn,
    *,
    seeds: Sequence[int],
    policy_version: int = 0,
) -> Rollout:
    """Run ``len(seeds)`` episodes (episode j reset with ``seeds[j]``) in waves of ``len(envs)``.

    Every episode runs until ``terminated`` or ``truncated``; the environments' own time limit
    sets T. The transitions come back episode by episode (each episode's steps contiguous, in
    the order of ``seeds``), whatever order the lockstep stepped them in.
    """
    if not envs:
        raise ValueError("run_episodes needs at least one environment")
    keys = TRANSITION_FIELDS
    rows: dict[str, list] = {k: [] for k in keys}
    returns: list[float] = []
    lengths: list[int] = []
    for start in range(0, len(seeds), len(envs)):
        wave = list(seeds[start : start + len(envs)])
        obs = [envs[j].reset(seed=int(s))[0] for j, s in enumerate(wave)]
        episode: list[dict[str, list]] = [{k: [] for k in keys} for _ in wave]
        active = list(range(len(wave)))
        while active:
            actions = act(np.stack([obs[j] for j in active]), [start + j for j in active])
            still = []
            for a, j in zip(actions, active):
                nxt, r, term, trunc, _ = envs[j].step(int(a))
                for k, v in zip(keys, (obs[j], int(a), float(r), nxt, bool(term), bool(trunc))):
                    episode[j][k].append(v)
                obs[j] = nxt
                if not (term or trunc):
                    still.append(j)
            active = still
        for ep in episode:
            for k in keys:
                rows[k] += ep[k]
            returns.append(float(sum(ep["rewards"])))
            lengths.append(len(ep["actions"]))
    n = len(rows["actions"])
    transitions = Transitions(
        obs=np.asarray(rows["obs"]),
        actions=np.asarray(rows["actions"], dtype=np.int64),
        rewards=np.asarray(rows["rewards"], dtype=np.float32),
        next_obs=np.asarray(rows["next_obs"]),
        terminated=np.asarray(rows["terminated"], dtype=np.bool_),
        truncated=np.asarray(rows["truncated"], dtype=np.bool_),
        policy_version=np.full(n, policy_version, dtype=np.int64),
    )
    return Rollout(transitions, returns, lengths, policy_version)
