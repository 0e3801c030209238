"""One configuration system: a frozen dataclass whose field help becomes ``rivc train --help``.

Symbols follow SPEC §5–6 (B, C, I, E, T, U, σ, α, β, γ). Every value is checked on
construction with an error that names it and says what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields

from rivc.algos.methods import METHODS as _METHODS
from rivc.algos.rstdp import RSTDPConfig
from rivc.envs.registry import parse_env_options
from rivc.nets import parse_convs
from rivc.quant import FLOAT_BITS
from rivc.snn.chips import PROFILES
from rivc.snn.core import NEURONS

METHODS = tuple(_METHODS)
"""Training methods (SPEC §7), see :mod:`rivc.algos.methods`."""


def _f(default, help: str, **kw):
    return field(default=default, metadata={"help": help, **kw})


@dataclass(frozen=True)
class TrainConfig:
    """Everything a run needs; the resolved copy is written to ``config.json`` in the run dir."""

    preset: str = _f("cartpole-quick", "name of the preset these values started from")
    env: str = _f("CartPole-v1", "gymnasium environment id")
    env_options: tuple[str, ...] = _f((), "constructor arguments of the environment, KEY=VALUE "
                                          "(e.g. trajectory=random clutter=8; docs/tasks.md)")
    method: str = _f("rivc", f"training method, one of {METHODS}")
    hidden: tuple[int, ...] = _f((256, 256), "widths of the fully connected hidden layers")
    convs: tuple[str, ...] = _f(("16x7s2", "32x5s2", "64x5s1", "64x3s1"),
                                "convolutions for image tasks, each OUTxKERNELsSTRIDE "
                                "(the paper's stack by default)")
    reward_scale: float = _f(1.0, "rewards are multiplied by this in the targets (logged "
                                  "rewards stay in the task's units)")
    bits: int = _f(4, "k: weight and activation bits, 1..32 (32 = float)")
    sigma: float = _f(1.0, "σ: maximum value of the quantized activation (> 0)")
    alpha: float = _f(0.99, "α: gap-increasing coefficient of CVI, in [0, 1]")
    beta: float = _f(1.0, "β: mellowmax / softmax inverse temperature (> 0)")
    gamma: float = _f(0.97, "γ: discount factor, in [0, 1]")
    batch_size: int = _f(32, "B: minibatch size")
    epochs: int = _f(1000, "C: epochs over D per iteration")
    iterations: int = _f(50, "I: iterations of Algorithm 1")
    episodes: int = _f(10, "E: episodes collected per iteration")
    horizon: int = _f(100, "T: steps per episode (time-limit truncation)")
    buffer_size: int | None = _f(None, "U: replay capacity; default 5·E·T")
    lr: float = _f(1e-3, "Adam learning rate on θf")
    neuron: str = _f("rate-exact", f"IF neuron variant, one of {NEURONS}")
    profile: str = _f("ideal", f"chip profile, one of {tuple(PROFILES)}")
    timesteps: int | None = _f(None, "SNN timesteps per action; default 2^k − 1 (at most 255)")
    norm_percentile: float = _f(99.9, "percentile of activations that DRL2SNN's normalization "
                                      "maps to the threshold, in (0, 100]; 100 = max")
    n_envs: int | None = _f(None, "environments the edge runs in lockstep; default E")
    seed: int = _f(0, "seed of everything (weights, episodes, minibatches, noise)")
    device: str = _f("cpu", "torch device of the learner (cpu, cuda)")
    threads: int | None = _f(None, "torch CPU threads of the learner; default torch's choice")
    rstdp: RSTDPConfig = field(default_factory=RSTDPConfig,
                               metadata={"help": "R-STDP hyperparameters (method r-stdp)"})

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def capacity(self) -> int:
        """U, with the paper's default ``5·E·T``."""
        if self.buffer_size is not None:
            return self.buffer_size
        return 5 * self.episodes * self.horizon

    @property
    def lockstep_envs(self) -> int:
        return self.n_envs if self.n_envs is not None else self.episodes

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        d["convs"] = list(self.convs)
        d["env_options"] = list(self.env_options)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}; known: {sorted(known)}")
        d = dict(d)
        for key in ("hidden", "convs", "env_options"):
            if key in d:
                d[key] = tuple(d[key])
        if isinstance(d.get("rstdp"), dict):
            d["rstdp"] = RSTDPConfig(**d["rstdp"])
        return cls(**d)


def _need(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _validate(c: TrainConfig) -> None:
    _need(c.method in METHODS, f"method must be one of {METHODS}, got {c.method!r}")
    _need(_is_int(c.bits) and 1 <= c.bits <= FLOAT_BITS,
          f"bits must be an integer in 1..{FLOAT_BITS} (32 = float), got {c.bits!r}")
    _need(_is_num(c.sigma) and c.sigma > 0, f"sigma must be a finite number > 0, got {c.sigma!r}")
    _need(_is_num(c.alpha) and 0 <= c.alpha <= 1, f"alpha must be in [0, 1], got {c.alpha!r}")
    _need(_is_num(c.beta) and c.beta > 0, f"beta must be a finite number > 0, got {c.beta!r}")
    _need(_is_num(c.gamma) and 0 <= c.gamma <= 1, f"gamma must be in [0, 1], got {c.gamma!r}")
    _need(_is_num(c.lr) and c.lr > 0, f"lr must be a finite number > 0, got {c.lr!r}")
    for name in ("batch_size", "epochs", "iterations", "episodes", "horizon"):
        v = getattr(c, name)
        _need(_is_int(v) and v >= 1, f"{name} must be a positive integer, got {v!r}")
    for name in ("buffer_size", "timesteps", "n_envs", "threads"):
        v = getattr(c, name)
        _need(v is None or (_is_int(v) and v >= 1),
              f"{name} must be a positive integer or unset, got {v!r}")
    _need(isinstance(c.hidden, tuple) and len(c.hidden) >= 1
          and all(_is_int(h) and h >= 1 for h in c.hidden),
          f"hidden must be one or more positive layer widths, got {c.hidden!r}")
    _need(isinstance(c.convs, tuple),
          f"convs must be a tuple of OUTxKERNELsSTRIDE, got {c.convs!r}")
    parse_convs(c.convs)
    _need(isinstance(c.env_options, tuple),
          f"env_options must be a tuple of KEY=VALUE, got {c.env_options!r}")
    parse_env_options(c.env_options)
    _need(_is_num(c.reward_scale) and c.reward_scale > 0,
          f"reward_scale must be a finite number > 0, got {c.reward_scale!r}")
    _need(_is_num(c.norm_percentile) and 0 < c.norm_percentile <= 100,
          f"norm_percentile must be in (0, 100], got {c.norm_percentile!r}")
    _need(c.neuron in NEURONS, f"neuron must be one of {NEURONS}, got {c.neuron!r}")
    _need(c.profile in PROFILES, f"profile must be one of {tuple(PROFILES)}, got {c.profile!r}")
    _need(_is_int(c.seed) and c.seed >= 0, f"seed must be a non-negative integer, got {c.seed!r}")
    _need(isinstance(c.device, str) and c.device.split(":")[0] in ("cpu", "cuda", "mps"),
          f"device must be cpu, cuda[:N] or mps, got {c.device!r}")


PRESETS: dict[str, dict] = {
    # SPEC §6 / paper Table 2, unchanged: C = 1000 epochs is meant for a GPU.
    "paper": dict(preset="paper", batch_size=32, epochs=1000, iterations=50, episodes=10,
                  horizon=100, sigma=1.0, alpha=0.99, beta=1.0, gamma=0.97),
    # Tuned for a 2-core CPU (docs/presets.md): C = 20 epochs instead of 1000, I = 25, a
    # larger replay (U = 10000) so that failures stay in D once episodes reach T, Adam 2e-3.
    "cartpole-quick": dict(preset="cartpole-quick", batch_size=32, epochs=20, iterations=25,
                           episodes=10, horizon=100, buffer_size=10_000, lr=2e-3),
    # Image tasks (SPEC §6). Rewards are pixels; reward_scale = 1/42 (half a frame) keeps the
    # values within what a bias-free 4-bit QNN with σ = 1 can output. The paper presets use the
    # paper's CNN and Table 2 (C = 1000: a GPU); the quick ones a small CNN (docs/presets.md).
    "visual-servo-paper": dict(preset="visual-servo-paper", env="VisualServo-v0", horizon=50,
                               batch_size=32, epochs=1000, iterations=50, episodes=10,
                               reward_scale=1 / 42),
    "pan-tilt-paper": dict(preset="pan-tilt-paper", env="PanTilt-v0", horizon=30,
                           batch_size=32, epochs=1000, iterations=30, episodes=10,
                           reward_scale=1 / 42),
    "visual-servo-quick": dict(preset="visual-servo-quick", env="VisualServo-v0", horizon=50,
                               convs=("8x8s4", "16x4s2"), hidden=(64,), batch_size=32,
                               epochs=10, iterations=20, episodes=10, buffer_size=2500,
                               lr=1e-3, reward_scale=1 / 42),
    "pan-tilt-quick": dict(preset="pan-tilt-quick", env="PanTilt-v0", horizon=30,
                           convs=("8x8s4", "16x4s2"), hidden=(64,), batch_size=32,
                           epochs=10, iterations=20, episodes=10, buffer_size=1500,
                           lr=1e-3, reward_scale=1 / 42),
    # For tests: a few seconds.
    "tiny": dict(preset="tiny", hidden=(32, 32), batch_size=32, epochs=2, iterations=2,
                 episodes=2, horizon=20),
}


def preset(name: str, **overrides) -> TrainConfig:
    """The config of preset ``name`` with ``overrides`` applied (and validated)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return TrainConfig(**{**PRESETS[name], **overrides})
