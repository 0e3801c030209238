"""The learner's configuration: every setting declared once, presets as overrides, one resolve.

:class:`TrainConfig` extends the task's settings (:class:`rivc.task.TaskConfig`, shared with
the edge) with the network, CVI, SNN, R-STDP and run settings. Field help and ranges become
``--help`` (:mod:`rivc.options`). Its defaults are the paper's values (Table 2); a preset is a
set of overrides of them (:data:`PRESETS`). :func:`resolve` applies what the method and the
chip force — α = 0 without GIO, k = 32 for the fp32 methods, the SNN's timesteps, U — so that
``config.json`` records the values that actually ran. Symbols follow docs/method.md (B, C, I,
E, T, U, σ, α, β, γ).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields

from rivc.learn.backends import check_chip_config
from rivc.learn.chips import (
    FLOAT_BITS,
    PROFILES,
    RETIRED_PROFILES_V02,
    default_timesteps,
    get_profile,
)
from rivc.learn.methods import METHODS as _METHODS
from rivc.learn.methods import get_method
from rivc.learn.rstdp_config import RSTDPConfig
from rivc.runtime.backends import DEFAULT_RUNTIME, runtime_names
from rivc.runtime.compile_setting import AUTO_MIN_SECONDS, AUTO_MIN_STEPS, COMPILE_CHOICES
from rivc.runtime.edge import MAX_TIMESTEPS
from rivc.runtime.geometry import parse_convs
from rivc.runtime.neuron import DEFAULT_NEURON, NEURONS
from rivc.task import TaskConfig, check_task, setting

METHODS = tuple(_METHODS)
"""Training methods (docs/method.md §7), see :mod:`rivc.learn.methods`."""

RUNTIMES = runtime_names()
"""What can run the behaviour policy (:mod:`rivc.runtime.backends`): ``sim`` (rivc's SNN
simulator) and each chip's runtime."""

_f = setting


@dataclass(frozen=True)
class TrainConfig(TaskConfig):
    """Everything a run needs; the resolved copy is written to ``config.json`` in the run dir."""

    preset: str = _f("paper", "name of the preset these values started from")
    method: str = _f("rivc", f"training method, one of {METHODS}")
    hidden: tuple[int, ...] = _f((256, 256), "widths of the fully connected hidden layers")
    convs: tuple[str, ...] = _f(("16x7s2", "32x5s2", "64x5s1", "64x3s1"),
                                "convolutions for image tasks, each OUTxKERNELsSTRIDE "
                                "(the paper's stack by default)")
    reward_scale: float = _f(1.0, "rewards are multiplied by this in the targets (logged "
                                  "rewards stay in the task's units)", lo=0, hi=1e6, open_lo=True)
    bits: int = _f(4, "k: weight and activation bits (32 = float)", lo=1, hi=FLOAT_BITS)
    sigma: float = _f(1.0, "σ: maximum value of the quantized activation (a whole number for "
                           "the quantized methods, so that the SNN is exact)", lo=0, hi=1000,
                      open_lo=True)
    alpha: float = _f(0.99, "α: gap-increasing coefficient of CVI", lo=0, hi=1)
    beta: float = _f(1.0, "β: mellowmax / softmax inverse temperature", lo=0, hi=1e4,
                     open_lo=True)
    gamma: float = _f(0.97, "γ: discount factor", lo=0, hi=1)
    batch_size: int = _f(32, "B: minibatch size", lo=1, hi=1_000_000)
    epochs: int = _f(1000, "C: epochs over D per iteration", lo=1, hi=1_000_000)
    iterations: int = _f(50, "I: iterations of Algorithm 1", lo=1, hi=1_000_000)
    episodes: int = _f(10, "E: episodes collected per iteration", lo=1, hi=100_000)
    buffer_size: int | None = _f(None, "U: replay capacity; default 5·E·T", lo=1,
                                 hi=100_000_000)
    lr: float = _f(1e-3, "Adam learning rate on θf", lo=0, hi=1, open_lo=True)
    neuron: str = _f(DEFAULT_NEURON, f"IF neuron variant, one of {NEURONS}")
    profile: str = _f("ideal", f"chip profile, one of {tuple(PROFILES)}; training builds the "
                               "QNN on the profile's grids (docs/deploy.md)")
    runtime: str = _f(DEFAULT_RUNTIME, f"what runs the behaviour policy, one of {RUNTIMES}: "
                                       "rivc's simulator, or a chip's engine, which needs "
                                       "the chip's profile (docs/deploy.md)")
    input_bounds: tuple[float, ...] = _f((), "per-feature bounds b of flat observations for a "
                                             "profile with quantized inputs; empty: 1 each")
    timesteps: int | None = _f(None, "SNN timesteps per action; default 2^k − 1 (at most 255)",
                               lo=1, hi=MAX_TIMESTEPS)
    norm_percentile: float = _f(99.9, "percentile of activations that DRL2SNN's normalization "
                                      "maps to the threshold; 100 = max", lo=0, hi=100,
                                open_lo=True)
    n_envs: int | None = _f(None, "environments the in-process edge runs in lockstep; "
                                  "default E", lo=1, hi=1024)
    seed: int = _f(0, "seed of everything (weights, episodes, minibatches, noise)", lo=0,
                   hi=2**63 - 1)
    device: str = _f("cpu", "torch device of the learner (cpu, cuda, cuda:N, mps)")
    threads: int | None = _f(None, "torch CPU threads of the learner; default torch's choice "
                             "(and 1 for the update of a net without convolutions, its "
                             "elementwise tanh and Adam on 2 where there are 2 cores)",
                             lo=1, hi=1024)
    compile: str = _f("auto", f"compile the update step and the in-process SNN simulation "
                              f"with inductor, one of {COMPILE_CHOICES}: auto = the update step "
                              f"when a full D makes an update of at least {AUTO_MIN_STEPS} "
                              "gradient steps, compiled (or loaded from $RIVC_CACHE_DIR) beside "
                              "the first iterations, which run eagerly meanwhile; on = before the "
                              "first update; the simulation after "
                              f"{AUTO_MIN_SECONDS:g} s of it; the same numbers either way "
                              "(docs/performance.md)")
    neurobench: int = _f(0, "every N iterations (and the last), NeuroBench's metrics of the "
                            "policy that collected the iteration's states, on up to 256 of "
                            "them, in the metrics row (nb_* keys; the neurobench extra, "
                            "docs/deploy.md); 0 = off", lo=0,
                         hi=1_000_000, metavar="N")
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

    @property
    def task(self) -> TaskConfig:
        return TaskConfig(env=self.env, env_options=self.env_options, horizon=self.horizon)

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for key in ("hidden", "convs", "env_options", "input_bounds"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        if not isinstance(d, dict):
            raise ValueError(f"a config must be a JSON object, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown config keys {unknown}; known: {sorted(known)}")
        d = dict(d)
        for key in ("hidden", "convs", "env_options", "input_bounds"):
            if key in d:
                if not isinstance(d[key], (list, tuple)):
                    raise ValueError(f"{key} must be a list, got {d[key]!r}")
                d[key] = tuple(d[key])
        if isinstance(d.get("rstdp"), dict):
            d["rstdp"] = RSTDPConfig(**d["rstdp"])
        return cls(**_migrate(d))


def _migrate(d: dict) -> dict:
    """Configs written before ``runtime`` and ``input_bounds`` existed (rivc 0.2): their
    ``drl2snn`` was the bias-free net, now ``drl2snn-nobias``; their ``akd1000`` profile
    re-quantized to other grids and cannot be continued as it was
    (:data:`rivc.learn.chips.RETIRED_PROFILES_V02`)."""
    if "runtime" in d:
        return d
    if d.get("method") == "drl2snn":
        d["method"] = "drl2snn-nobias"
    if d.get("profile") in RETIRED_PROFILES_V02:
        raise ValueError(RETIRED_PROFILES_V02[d["profile"]])
    return d


def _need(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


def _validate(c: TrainConfig) -> None:
    _need(c.method in METHODS, f"method must be one of {METHODS}, got {c.method!r}")
    check_task(c)  # the task's settings and every field's declared range
    if get_method(c.method).quantized:
        _need(float(c.sigma).is_integer(),
              f"sigma must be a whole number for the quantized methods, got {c.sigma!r}: with a "
              "fractional σ the SNN's membranes can land exactly half-way between two spike "
              "counts, and the conversion would no longer be exact")
    _need(isinstance(c.hidden, tuple) and len(c.hidden) >= 1
          and all(isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= 65536
                  for h in c.hidden),
          f"hidden must be one or more layer widths in 1..65536, got {c.hidden!r}")
    _need(isinstance(c.convs, tuple),
          f"convs must be a tuple of OUTxKERNELsSTRIDE, got {c.convs!r}")
    parse_convs(c.convs)
    _need(c.neuron in NEURONS, f"neuron must be one of {NEURONS}, got {c.neuron!r}")
    _need(c.profile in PROFILES, f"profile must be one of {tuple(PROFILES)}, got {c.profile!r}")
    _need(c.compile in COMPILE_CHOICES,
          f"compile must be one of {COMPILE_CHOICES}, got {c.compile!r}")
    _need(c.runtime in runtime_names(),
          f"runtime must be one of {runtime_names()}, got {c.runtime!r}")
    check_chip_config(runtime=c.runtime, profile=c.profile, method=get_method(c.method))
    _need(isinstance(c.input_bounds, tuple) and all(
        isinstance(b, (int, float)) and not isinstance(b, bool) and 0 < b < float("inf")
        for b in c.input_bounds),
          f"input_bounds must be finite numbers > 0, got {c.input_bounds!r}")
    _need(not c.input_bounds or get_profile(c.profile).quantized_vector_input,
          f"input_bounds apply to a profile that quantizes flat observations (akd1000), not "
          f"to {c.profile!r}")
    _need(isinstance(c.preset, str), f"preset must be a name, got {c.preset!r}")
    _need(isinstance(c.rstdp, RSTDPConfig), "rstdp must be an RSTDPConfig")
    check_device(c.device)


def check_device(device: str) -> None:
    """Refuse a torch device name that is malformed or not present on this machine."""
    import re

    m = re.fullmatch(r"(cpu|cuda|mps)(?::(\d{1,3}))?", device) if isinstance(device, str) else None
    _need(m is not None, f"device must be cpu, cuda, cuda:N or mps, got {device!r}")
    kind, index = m.group(1), m.group(2)
    if kind == "cpu":
        return
    import torch

    if kind == "mps":
        _need(torch.backends.mps.is_available(), "device mps is not available on this machine")
        return
    count = torch.cuda.device_count()
    _need(count > 0, f"device {device} is not available: torch sees no CUDA GPU here")
    _need(index is None or int(index) < count,
          f"device {device} is not available: torch sees {count} CUDA GPU(s), cuda:0.."
          f"cuda:{count - 1}")


def chip_input_bounds(cfg: TrainConfig, obs_shape: tuple[int, ...]) -> tuple[float, ...] | None:
    """The per-feature bounds ``b`` of quantized flat observations under the config's profile
    (the config's ``input_bounds``, else 1 for every feature: the tasks' observations are
    already scaled to about [−1, 1] at the edge, :data:`rivc.envs.registry.OBS_SCALE`), or
    ``None`` when the chip reads the observation as it is (``ideal``; camera frames)."""
    _need(not cfg.input_bounds or len(obs_shape) == 1,
          f"input_bounds quantize flat observations; this task's are {list(obs_shape)}")
    if not get_profile(cfg.profile).quantized_vector_input or len(obs_shape) != 1:
        return None
    bounds = cfg.input_bounds or (1.0,) * obs_shape[0]
    _need(len(bounds) == obs_shape[0], f"input_bounds gives {len(bounds)} features, the "
          f"task's observations have {obs_shape[0]}")
    return tuple(float(b) for b in bounds)


def chip_timesteps(cfg: TrainConfig) -> int:
    """SNN timesteps: the config's, else ``2^k − 1`` for the config's bits (and the chip's).

    fp32 methods use the same chip timesteps as the k-bit ones (from the configured k), so that
    only the training differs between methods.
    """
    if cfg.timesteps is not None:
        return cfg.timesteps
    chip_bits = get_profile(cfg.profile).activation_bits
    return default_timesteps(cfg.bits if chip_bits is None else min(cfg.bits, chip_bits))


def resolve(cfg: TrainConfig) -> TrainConfig:
    """The values that actually run: timesteps from k and the chip, U = 5·E·T when unset, then
    what the method forces (α = 0 without GIO, k = 32 when it trains fp32 weights).
    Idempotent: ``resolve(resolve(c)) == resolve(c)``."""
    method = get_method(cfg.method)
    changes: dict = {"timesteps": chip_timesteps(cfg), "buffer_size": cfg.capacity}
    if not method.gio:
        changes["alpha"] = 0.0
    if not method.quantized:
        changes["bits"] = FLOAT_BITS
    else:
        chip = get_profile(cfg.profile)
        if chip.train_on_grid:  # the QNN is built on the chip's activation grid: decided here
            changes["bits"] = chip.activation(cfg.bits)  # only (config.json records what ran)
    return cfg.replace(**changes)


AKIDA_CONVS = ("16x3s2", "32x3s2p1", "64x3s2p1", "64x3s1p1")
"""The paper-sized Akida-mappable stack: 84² → 41² → 21² → 11² → 11², then FC 256, 256 (FC1 has
1.98 M weights, the paper CNN's 2.36 M)."""

PRESETS: dict[str, dict] = {
    # Paper Table 2, the defaults themselves: C = 1000 epochs is meant for a GPU.
    "paper": {},
    # Tuned for a 2-core CPU (docs/presets.md): C = 20 epochs instead of 1000, I = 25, a
    # larger replay (U = 10000) so that failures stay in D once episodes reach T, Adam 2e-3.
    "cartpole-quick": dict(epochs=20, iterations=25, buffer_size=10_000, lr=2e-3),
    # Image tasks (docs/tasks.md). Rewards are pixels; reward_scale = 1/42 (half a frame) keeps
    # the values within what a bias-free 4-bit QNN with σ = 1 can output. The paper presets use
    # the paper's CNN and Table 2 (C = 1000: a GPU); the quick ones a small CNN
    # (docs/presets.md).
    "visual-servo-paper": dict(env="VisualServo-v0", horizon=50, reward_scale=1 / 42),
    "pan-tilt-paper": dict(env="PanTilt-v0", horizon=30, iterations=30, reward_scale=1 / 42),
    "visual-servo-quick": dict(env="VisualServo-v0", horizon=50, convs=("8x8s4", "16x4s2"),
                               hidden=(64,), epochs=10, iterations=20, buffer_size=2500,
                               reward_scale=1 / 42),
    "pan-tilt-quick": dict(env="PanTilt-v0", horizon=30, convs=("8x8s4", "16x4s2"),
                           hidden=(64,), epochs=10, iterations=20, buffer_size=1500,
                           reward_scale=1 / 42),
    # Akida-mappable CNNs (docs/deploy.md): 3×3 convolutions only, stride 2 with 'same'
    # padding on odd sizes (84 → 41 → 21 → 11), trained on the akd1000 profile's grids so that
    # the Akida model is θq exactly. The quick ones match the quick presets' size.
    "visual-servo-akida-quick": dict(env="VisualServo-v0", horizon=50, profile="akd1000",
                                     convs=("8x3s2", "16x3s2p1", "16x3s2p1"), hidden=(64,),
                                     epochs=10, iterations=20, buffer_size=2500,
                                     reward_scale=1 / 42),
    "pan-tilt-akida-quick": dict(env="PanTilt-v0", horizon=30, profile="akd1000",
                                 convs=("8x3s2", "16x3s2p1", "16x3s2p1"), hidden=(64,),
                                 epochs=10, iterations=20, buffer_size=1500, reward_scale=1 / 42),
    "visual-servo-akida-paper": dict(env="VisualServo-v0", horizon=50, profile="akd1000",
                                     convs=AKIDA_CONVS, reward_scale=1 / 42),
    "pan-tilt-akida-paper": dict(env="PanTilt-v0", horizon=30, iterations=30, profile="akd1000",
                                 convs=AKIDA_CONVS, reward_scale=1 / 42),
    # For tests: a few seconds (nothing compiled: a compile would cost more than it saves).
    "tiny": dict(hidden=(32, 32), epochs=2, iterations=2, episodes=2, horizon=20, compile="off"),
    "tiny-visual-servo": dict(env="VisualServo-v0", horizon=8, convs=("4x8s4",), hidden=(16,),
                              epochs=1, iterations=2, episodes=2, reward_scale=1 / 42,
                              compile="off"),
    "tiny-pan-tilt": dict(env="PanTilt-v0", horizon=8, convs=("4x8s4",), hidden=(16,),
                          epochs=1, iterations=2, episodes=2, reward_scale=1 / 42,
                          compile="off"),
    "tiny-visual-servo-akida": dict(env="VisualServo-v0", horizon=8, profile="akd1000",
                                    convs=("4x3s2",), hidden=(16,), epochs=1, iterations=2,
                                    episodes=2, reward_scale=1 / 42, compile="off"),
    "tiny-pan-tilt-akida": dict(env="PanTilt-v0", horizon=8, profile="akd1000",
                                convs=("4x3s2",), hidden=(16,), epochs=1, iterations=2,
                                episodes=2, reward_scale=1 / 42, compile="off"),
}


def preset(name: str, **overrides) -> TrainConfig:
    """The (unresolved) config of preset ``name`` with ``overrides`` applied and validated."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {sorted(PRESETS)}")
    return TrainConfig(**{"preset": name, **PRESETS[name], **overrides})
