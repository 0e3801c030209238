"""rivc — Robust Iterative Value Conversion: deep RL of SNN policies for neurochip-driven robots.

See ``SPEC.md`` (the method pinned down) and the README for the data flow. Modules:
:mod:`rivc.quant` (SPEC §2), :mod:`rivc.nets`, :mod:`rivc.algos.cvi` (SPEC §3),
:mod:`rivc.snn` (SPEC §4), :mod:`rivc.loop` (Algorithm 1, SPEC §5), :mod:`rivc.config` (§6).
"""

__version__ = "0.1.0"

from rivc import envs as _envs  # noqa: E402,F401  (registers VisualServo-v0 and PanTilt-v0)
