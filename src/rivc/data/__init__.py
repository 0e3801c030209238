"""Transitions, the FIFO replay D, and episodes with any policy."""

from rivc.data.buffer import ReplayBuffer, Transitions

__all__ = ["ReplayBuffer", "Transitions"]
