"""The one seeding rule of rivc (docs/method.md, "Seeds").

Every random stream of a run is ``derive_seed(run_seed, *stream)``: a 63-bit integer from
NumPy's ``SeedSequence`` of the run's seed and the stream's numbers. The streams are named
here, once; nothing else in the package picks a seed. An episode is seeded on its own
(:func:`episode_seeds`), so what an episode does depends only on its policy version's seed and
its index — not on which edge ran it or what ran beside it.

This module is part of the seam: both wings import it and it imports neither.
"""

from __future__ import annotations

import numpy as np

STREAM_INIT = 0
"""The network's initial weights (``derive_seed(seed, STREAM_INIT)``)."""
STREAM_EPISODES = 1
"""A policy version's episodes: ``derive_seed(seed, version, STREAM_EPISODES)``."""
STREAM_UPDATE = 2
"""An iteration's minibatch shuffles and weight noise: ``derive_seed(seed, it, STREAM_UPDATE)``."""
STREAM_NORM_STATES = 3
"""The stand-in states of the first normalization: ``derive_seed(seed, 0, STREAM_NORM_STATES)``."""
STREAM_RENDER = 7
"""``rivc render``'s episode: ``derive_seed(seed, STREAM_RENDER)``."""

MAX_RESET_SEED = 2**31 - 1
"""Environment reset seeds are drawn from ``0..MAX_RESET_SEED − 1``."""
MAX_ACTION_SEED = 2**62
"""Action-sampling seeds are drawn from ``0..MAX_ACTION_SEED − 1``."""


def derive_seed(seed: int, *stream: int) -> int:
    """A 63-bit seed for one stream (iteration, purpose) of run ``seed``."""
    return int(np.random.SeedSequence([seed, *stream]).generate_state(2, np.uint64)[0] >> 1)


def episode_seeds(policy_seed: int, n_episodes: int) -> tuple[list[int], list[int]]:
    """(environment reset seeds, action-sampling seeds) of ``n_episodes`` episodes of a policy
    whose seed is ``policy_seed``: episode j resets with the first list's j-th value and samples
    its actions from a generator seeded with the second's."""
    rng = np.random.default_rng(policy_seed)
    resets = rng.integers(0, MAX_RESET_SEED, size=n_episodes).tolist()
    actions = rng.integers(0, MAX_ACTION_SEED, size=n_episodes).tolist()
    return resets, actions
