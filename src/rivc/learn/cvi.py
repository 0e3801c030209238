"""Conservative value iteration with the gap-increasing operator (docs/method.md §3; paper
Eq. 6–9, 15).

- Mellowmax (log-mean-exp): ``m_β P(s) = (logsumexp_a(β·P(s, a)) − log|A|) / β``.
- Behaviour policy: ``π(a|s) = softmax(β·P(s, ·))``.
- Target with the target network θ⁻ for both mellowmax terms::

      y = r + γ·(1 − terminated)·m_β P(s'; θ⁻) + α·( P(s, a; θ⁻) − m_β P(s; θ⁻) )

  bootstrapping through truncation (time limit), stopping only at true termination.
- Loss: ``½·(y − P(s, a; θq_noisy))²``, mean over the minibatch.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def mellowmax(p: Tensor, beta: float) -> Tensor:
    """``m_β p = (logsumexp(β·p) − log|A|) / β`` over the last dimension."""
    if not beta > 0:
        raise ValueError(f"beta must be > 0, got {beta!r}")
    n_actions = p.shape[-1]
    return (torch.logsumexp(beta * p, dim=-1) - math.log(n_actions)) / beta


def cvi_targets(
    *,
    p_next: Tensor,
    p_now: Tensor,
    actions: Tensor,
    rewards: Tensor,
    terminated: Tensor,
    alpha: float,
    beta: float,
    gamma: float,
) -> Tensor:
    """CVI/GIO targets ``y`` of shape ``[N]``.

    ``p_next = P(s'; θ⁻)`` and ``p_now = P(s; θ⁻)`` are ``[N, A]``; ``actions`` ``[N]`` (int),
    ``rewards`` and ``terminated`` ``[N]`` (``terminated`` true only at a real terminal state,
    never at a time-limit truncation). ``alpha = 0`` gives soft value iteration with mellowmax
    ("RIVC w/o GIO").
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
    not_done = 1.0 - terminated.to(p_next.dtype)
    p_sa = p_now.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    gap = p_sa - mellowmax(p_now, beta)
    return rewards.to(p_next.dtype) + gamma * not_done * mellowmax(p_next, beta) + alpha * gap


def dqn_targets(*, p_next: Tensor, rewards: Tensor, terminated: Tensor, gamma: float) -> Tensor:
    """Q-learning target ``y = r + γ·(1 − terminated)·max_a' Q(s', a')``.

    The α = 0, β → ∞ limit of :func:`cvi_targets` (DQN, the DRL2SNN baseline).
    """
    not_done = 1.0 - terminated.to(p_next.dtype)
    return rewards.to(p_next.dtype) + gamma * not_done * p_next.max(dim=-1).values


def td_loss(y: Tensor, p_sa: Tensor) -> Tensor:
    """``½·(y − P(s, a))²``, mean over the minibatch (paper Eq. 15)."""
    return 0.5 * (y - p_sa).square().mean()
