"""SNN conversion and simulation (SPEC §4)."""

from rivc.snn.chips import PROFILES, ChipProfile, get_profile
from rivc.snn.convert import agreement_rate, convert, default_timesteps
from rivc.snn.core import NEURONS, SNN, SNNLayer
from rivc.snn.fpnn import FPNN
from rivc.snn.normalize import layer_scales, normalize
from rivc.snn.simulate import simulate

__all__ = [
    "FPNN",
    "layer_scales",
    "normalize",
    "NEURONS",
    "PROFILES",
    "SNN",
    "ChipProfile",
    "SNNLayer",
    "agreement_rate",
    "convert",
    "default_timesteps",
    "get_profile",
    "simulate",
]
