"""The behaviour policy every runtime is sampled with: ``a ~ softmax(β·P(s, ·))`` (paper Eq. 9).

No ε-greedy. Each episode samples from its own generator, seeded by its action seed
(:func:`rivc.seeding.episode_seeds`), so an episode's actions depend only on its seed and the
policy — not on which other episodes ran beside it (in lockstep here, or on other edges).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor


def softmax_policy(p: Tensor, beta: float) -> Tensor:
    """``π(a|s) = softmax(β·P(s, ·))`` (paper Eq. 9)."""
    return torch.softmax(beta * p, dim=-1)


class SoftmaxPolicy:
    """Action sampling ``a ~ softmax(β·P(s, ·))``, or argmax when ``greedy``. ``p_fn`` maps
    observations ``[M, ...]`` to ``P`` ``[M, A]``: an SNN, an FPNN, a QNN."""

    def __init__(self, p_fn: Callable[[Tensor], Tensor], *, beta: float,
                 episode_seeds: list[int], greedy: bool = False) -> None:
        self.p_fn = p_fn
        self.beta = beta
        self.greedy = greedy
        self.generators = [torch.Generator().manual_seed(int(s)) for s in episode_seeds]

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, episodes: list[int]) -> np.ndarray:
        p = self.p_fn(torch.as_tensor(obs, dtype=torch.float32))
        if self.greedy:
            return p.argmax(-1).numpy()
        pi = softmax_policy(p.double(), self.beta)
        return np.array([int(torch.multinomial(pi[i], 1, generator=self.generators[j]))
                         for i, j in enumerate(episodes)], dtype=np.int64)
