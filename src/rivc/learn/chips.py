"""Chip profiles (docs/method.md §4): the weight grid and activation resolution an SNN may use.

A profile says how many bits the chip gives the input layer's weights, the hidden layers'
weights and the activations. A QNN trained with more bits than the chip has is re-quantized to
the chip's grid at conversion (the loss the paper's bit sweep measures); the activation bits set
the default number of timesteps, ``2^bits − 1``.
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_DEFAULT_TIMESTEP_BITS = 8
"""Default timesteps are capped at ``2^8 − 1 = 255`` (k = 16 or 32 with the ideal profile)."""


@dataclass(frozen=True)
class ChipProfile:
    """What a neurochip can represent.

    ``None`` means "whatever the QNN has" (no re-quantization).
    """

    name: str
    input_weight_bits: int | None
    """Weight bits of the first layer (reads the observation)."""
    weight_bits: int | None
    """Weight bits of every later layer."""
    activation_bits: int | None
    """Activation (spike-count) bits; the default timesteps are ``2^bits − 1``."""
    description: str = ""


PROFILES: dict[str, ChipProfile] = {
    "ideal": ChipProfile(
        "ideal",
        None,
        None,
        None,
        "no re-quantization: the SNN uses the QNN's own grid; timesteps 2^k − 1 (at most 255)",
    ),
    "akd1000": ChipProfile(
        "akd1000",
        8,
        4,
        4,
        "BrainChip Akida AKD1000 (Akida v1) limits: input-layer weights <= 8 bits, hidden "
        "weights <= 4 bits, activations <= 4 bits (the chip's 8-bit input is not simulated)",
    ),
}


def default_timesteps(activation_bits: int) -> int:
    """``2^k − 1`` for the activation bits, capped at ``2^8 − 1``."""
    return 2 ** min(activation_bits, MAX_DEFAULT_TIMESTEP_BITS) - 1


def get_profile(name: str) -> ChipProfile:
    """The profile called ``name``; a ``ValueError`` lists the known ones otherwise."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown chip profile {name!r}; known: {sorted(PROFILES)}") from None
