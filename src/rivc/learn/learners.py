"""The learners behind one protocol: what the server holds and how it updates it.

:class:`Learner` is everything the loop (:mod:`rivc.learn.loop`) and the run directory
(:mod:`rivc.learn.run`) ask of a learner; :class:`GradientLearner` (θf trained by backprop on
CVI / DQN targets, every method but R-STDP) and :class:`RSTDPLearner` (the SNN's own weights,
reward-modulated STDP) implement all of it. One update of the gradient learner
(docs/method.md §5, step 3)::

    θ⁻ = θf;  y = targets for all of D                once: θ⁻ is fixed for the iteration
    C epochs: shuffle D, minibatches of B, loss ½(y − P(s,a; Q_noisy(θf)))², Adam step on θf
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from rivc.io import check_regular
from rivc.learn.backends import get_chip
from rivc.learn.buffer import ReplayBuffer
from rivc.learn.chips import get_profile
from rivc.learn.config import TrainConfig, chip_input_bounds
from rivc.learn.convert import agreement_rate, convert, fpnn_runtime
from rivc.learn.cvi import cvi_targets, dqn_targets, td_loss
from rivc.learn.draws import NoiseFeed, UpdateDraws, noise_layout, step_noise
from rivc.learn.fused import (
    AUTO_MIN_STEPS,
    CompiledUpdate,
    cache_dir,
    flush_denormals,
    should_compile,
    use_cache_dir,
)
from rivc.learn.fused import num_threads as _num_threads
from rivc.learn.methods import Method, get_method
from rivc.learn.nets import QNet, cnn, mlp, parse_convs
from rivc.learn.normalize import normalize
from rivc.learn.ptq import PostQuantized, needs_post_quantization, post_quantize, timestep_bits
from rivc.learn.quant import FLOAT_BITS, QConv2d
from rivc.learn.rstdp import returns_to_go, rstdp_delta, rstdp_step
from rivc.runtime.collector import PolicyArtifact, Runtime, TaskSpaces
from rivc.runtime.inputs import InputEncoding
from rivc.runtime.kernels import check_setting
from rivc.runtime.rstdp_net import RSTDPNet
from rivc.runtime.snn import SNN
from rivc.seeding import (
    STREAM_EPISODES,
    STREAM_INIT,
    STREAM_NORM_STATES,
    STREAM_UPDATE,
    derive_seed,
)

THETA_F, OPTIMIZER = "theta_f.safetensors", "optimizer.safetensors"


@dataclass(frozen=True)
class Update:
    """What an update reports: the mean loss (``None`` without one) and the gradient steps."""

    loss: float | None
    steps: int


class Learner(Protocol):
    """The server side as the loop sees it."""

    cfg: TrainConfig
    spaces: TaskSpaces
    buffer: ReplayBuffer

    def policy(self, version: int) -> PolicyArtifact:
        """Policy ``version`` for the edge (θs = convert(Q(θf)), R-STDP's SNN, or the FPNN)."""
        ...

    def snn(self) -> Runtime:
        """The SNN policy of the latest :meth:`policy` (what ``snn_policy.safetensors`` holds)."""
        ...

    def chip_policy(self) -> Runtime | None:
        """The chip's artifact of the current policy (a chip's ``--runtime``), else None."""
        ...

    def agreement(self, states: np.ndarray) -> float | None:
        """Argmax agreement of the trained net and :meth:`snn` on ``states``; ``None`` where
        the trained net is the SNN itself."""
        ...

    def prepare(self, progress: Callable[[str], None]) -> None:
        """Work to start before the first iteration (the update step's compile)."""
        ...

    def update(self, iteration: int) -> Update: ...

    def save_state(self, folder: Path) -> None:
        """Write the trained weights (and optimizer state) into ``folder``."""
        ...

    def load_state(self, folder: Path) -> None: ...


# ------------------------------------------------------------------------------ targets


@torch.no_grad()
def compute_targets(qnet: QNet, data: dict[str, torch.Tensor], cfg: TrainConfig,
                    chunk: int | None = None) -> torch.Tensor:
    """Targets ``y`` for all of D with θ⁻ = the current θf (no noise), docs/method.md §3.

    CVI with the config's α — resolved (:func:`rivc.learn.config.resolve`), so 0 for
    ``rivc-no-gio`` — or the DQN max target (``drl2snn``), as the method says. D goes through
    the network in chunks (default: about 2^24 input values, e.g. 792 camera frames).
    """
    method = get_method(cfg.method)
    if chunk is None:
        chunk = max(256, 2**24 // max(1, data["obs"][0].numel()))
    ys = []
    for s in range(0, len(data["actions"]), chunk):
        sl = slice(s, s + chunk)
        p_next = qnet(data["next_obs"][sl])
        rewards = data["rewards"][sl] * cfg.reward_scale
        if method.target == "dqn":
            ys.append(dqn_targets(p_next=p_next, rewards=rewards,
                                  terminated=data["terminated"][sl], gamma=cfg.gamma))
            continue
        ys.append(cvi_targets(
            p_next=p_next, p_now=qnet(data["obs"][sl]),
            actions=data["actions"][sl], rewards=rewards,
            terminated=data["terminated"][sl], alpha=cfg.alpha, beta=cfg.beta, gamma=cfg.gamma,
        ))
    return torch.cat(ys)


def n_minibatches(n: int, batch_size: int) -> int:
    """``round(|D| / B)`` minibatches an epoch, at least one (Algorithm 1)."""
    return max(1, round(n / batch_size))


def update_threads(qnet: QNet, threads: int | None, device: torch.device) -> int | None:
    """Torch CPU threads for an update of ``qnet``: ``threads`` when given; else one for a
    net without convolutions, whose matrix products (32 × 256 · 256 × 256 on the CartPole
    MLP) are too small to gain from a second thread (docs/performance.md); else torch's
    choice (``None``)."""
    if threads is not None or device.type != "cpu":
        return threads
    return None if any(isinstance(layer, QConv2d) for layer in qnet.layers) else 1


def compiled_update(qnet: QNet, opt: torch.optim.Optimizer, compile: str, *, steps: int,
                    batch_size: int, obs: torch.Tensor, threads: int | None,
                    fixed_threads: bool = False) -> CompiledUpdate | None:
    """The compiled step an update of ``steps`` steps uses under ``compile``: none with
    ``off``; with ``on`` one that is built (or loaded) before its first step; with ``auto``
    one that is used once it is there: built in the background when this update has
    :data:`~rivc.learn.fused.AUTO_MIN_STEPS` steps or more, or started ahead
    (:meth:`GradientLearner.prepare`)."""
    if check_setting(compile) == "off":
        return None
    step = CompiledUpdate(qnet, opt, wait=compile == "on",
                          spread=1 if fixed_threads else None)
    if compile == "auto" and steps >= AUTO_MIN_STEPS:
        step.start(step.example(batch_size, tuple(obs.shape[1:]), obs.dtype), threads)
    return step


def _eager_step(qnet: QNet, opt: torch.optim.Optimizer, layout, key: torch.Tensor,
                o: torch.Tensor, a: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """One autograd step; returns ``y − P(s, a)`` (detached)."""
    p_all = qnet(o, noise=True, generator=NoiseFeed(step_noise(layout, key)))
    p_sa = p_all.gather(1, a[:, None]).squeeze(1)
    loss = td_loss(t, p_sa)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return (t - p_sa).detach()


def mean_loss(ds: list[torch.Tensor]) -> float:
    """The mean over steps of ``½·mean((y − P(s, a))²)`` from each step's ``y − P(s, a)``,
    computed after the update (the same code for the compiled and the eager steps)."""
    if not ds:
        return 0.0
    by_size: dict[int, list[torch.Tensor]] = {}
    for d in ds:
        by_size.setdefault(len(d), []).append(d)
    total = sum(float((0.5 * torch.stack(g).square().mean(1)).sum()) for g in by_size.values())
    return total / len(ds)


def fit_targets(qnet: QNet, opt: torch.optim.Optimizer, obs: torch.Tensor,
                actions: torch.Tensor, y: torch.Tensor, *, epochs: int, batch_size: int,
                seed: int, compile: str = "off", threads: int | None = None
                ) -> tuple[float, int]:
    """C epochs of minibatch regression of ``P(s, a; Q_noisy(θf))`` on fixed ``y``.

    ``seed`` drives the shuffles and the weight noise (:class:`rivc.learn.draws.UpdateDraws`).
    ``compile`` (``auto``/``on``/``off``, :func:`compiled_update`) runs full minibatches
    through the compiled step of :mod:`rivc.learn.fused`, which computes the same θf; ``off``
    (and a short last minibatch, and ``auto`` until the step is compiled) uses autograd.
    ``threads``: torch CPU threads for the update (:func:`update_threads` when ``None``).
    Returns the mean loss over every step and the number of gradient steps.
    """
    n, device = len(y), obs.device
    per_epoch = n_minibatches(n, batch_size)
    fixed = threads is not None  # the user's thread count holds for tanh too
    threads = update_threads(qnet, threads, device)
    step = compiled_update(qnet, opt, compile, steps=epochs * per_epoch,
                           batch_size=batch_size, obs=obs, threads=threads, fixed_threads=fixed)
    draws = UpdateDraws(n=n, epochs=epochs, steps_per_epoch=per_epoch, seed=seed,
                        device=device)
    layout, ds = noise_layout(qnet), []
    with flush_denormals(), _num_threads(threads):
        for _ in range(epochs):
            perm = draws.permutation()
            # one gather an epoch (index_select: the rows of obs[perm], 20× faster on camera
            # frames); each minibatch is then a slice of it
            eo, ea, ey = (obs.index_select(0, perm), actions.index_select(0, perm),
                          y.index_select(0, perm))
            for k in range(per_epoch):
                sl = slice(k * batch_size, (k + 1) * batch_size)
                o, a, t = eo[sl], ea[sl], ey[sl]
                key = draws.key()
                d = step(key, o, a, t) if step is not None and len(t) == batch_size else None
                if d is None:  # autograd: compile off, failed or not ready, a short batch
                    d = _eager_step(qnet, opt, layout, key, o, a, t)
                ds.append(d)
    return mean_loss(ds), len(ds)


# ------------------------------------------------------------------------------ networks


def input_scale(obs_dtype: str) -> float:
    """1/255 for uint8 camera frames (the first layer reads intensities in [0, 1]), else 1."""
    return 1.0 / 255.0 if np.dtype(obs_dtype) == np.uint8 else 1.0


def build_net(cfg: TrainConfig, spaces: TaskSpaces) -> QNet:
    """The network the (resolved) config trains: a k-bit QNN, or fp32 (k = 32).

    Flat observations get the MLP (``cfg.hidden``), images ``[C, H, W]`` the CNN
    (``cfg.convs``, then ``cfg.hidden``). A quantized net is built on the chip profile's grids
    (each layer's weight bits, the activation bits, quantized flat inputs), so that the QNN the
    learner trains is the one the chip runs. The activation bits are the config's: resolve
    (:func:`rivc.learn.config.resolve`) decided them once, from k and the chip.
    """
    _check_resolved(cfg)
    method = get_method(cfg.method)
    obs_shape = tuple(spaces.obs_shape)
    chip = get_profile(cfg.profile)
    convs = parse_convs(cfg.convs) if len(obs_shape) == 3 else ()
    kinds = ("conv",) * len(convs) + ("linear",) * (len(cfg.hidden) + 1)
    quantized = method.quantized and cfg.bits < FLOAT_BITS and chip.train_on_grid
    kw = dict(bits=cfg.bits, sigma=cfg.sigma,
              activation=method.activation,
              layer_bits=chip.layer_bits(cfg.bits, kinds) if quantized else None)
    inputs = InputEncoding(scale=input_scale(spaces.obs_dtype), constant=method.input_bias)
    if len(obs_shape) == 1:
        bounds = chip_input_bounds(cfg, obs_shape) if quantized else None
        return mlp(obs_shape[0], cfg.hidden, spaces.n_actions,
                   inputs=dataclasses.replace(inputs, bounds=bounds), **kw)
    if len(obs_shape) == 3:
        return cnn(obs_shape, spaces.n_actions, convs=convs, hidden=cfg.hidden, inputs=inputs,
                   **kw)
    raise ValueError(f"observations must be flat [D] or images [C, H, W], got shape {obs_shape}")


def check_buildable(cfg: TrainConfig, spaces: TaskSpaces) -> None:
    """Raise the ``ValueError`` a run would hit at its first iteration — the network cannot be
    built for these spaces, or (a chip's ``--runtime``) has no exact model on the chip —
    before the run directory is written."""
    if get_method(cfg.method).learner != "gradient":
        return
    net = build_net(cfg, spaces)
    chip = get_chip(cfg.runtime)
    if chip is not None:
        shape = tuple(spaces.obs_shape)
        if needs_post_quantization(net, cfg.profile):  # the untrained net's, on random states
            gen = torch.Generator().manual_seed(0)
            states = (torch.randint(0, 256, (64, *shape), generator=gen).float()
                      if np.dtype(spaces.obs_dtype) == np.uint8 else torch.randn(64, *shape,
                                                                                 generator=gen))
            net = post_quantize(net, states, profile=cfg.profile,
                                input_bounds=chip_input_bounds(cfg, shape),
                                percentile=cfg.norm_percentile)
        chip.plan(net, shape)


def _cpu_copy(qnet: QNet) -> QNet:
    if next(qnet.parameters()).device.type == "cpu":
        return qnet
    return copy.deepcopy(qnet).cpu()


def _check_resolved(cfg: TrainConfig) -> None:
    if cfg.timesteps is None or cfg.buffer_size is None:
        raise ValueError("a learner needs a resolved config (rivc.learn.config.resolve)")


# ------------------------------------------------------------------------------ learners


class GradientLearner:
    """θf, its optimizer, the replay D, conversion and the gradient update."""

    def __init__(self, cfg: TrainConfig, *, spaces: TaskSpaces) -> None:
        _check_resolved(cfg)
        self.cfg = cfg
        self.method: Method = get_method(cfg.method)
        self.spaces = spaces
        torch.manual_seed(derive_seed(cfg.seed, STREAM_INIT))
        self.qnet = build_net(cfg, spaces)
        self.qnet.to(cfg.device)
        self.opt = torch.optim.Adam(self.qnet.parameters(), lr=cfg.lr, fused=True)
        self.buffer = ReplayBuffer(capacity=cfg.capacity, obs_shape=spaces.obs_shape,
                                   obs_dtype=spaces.obs_dtype)
        self.chip = get_chip(cfg.runtime)
        self._snn: SNN | None = None
        self._chip_policy: Runtime | None = None
        self._pq: PostQuantized | None = None

    def prepare(self, progress: Callable[[str], None]) -> None:
        """Before the first iteration: start compiling the update step in the background
        (or loading it from :func:`rivc.learn.fused.cache_dir`), when this run's largest
        update (D full) will use it; say so in one line."""
        cfg = self.cfg
        steps = cfg.epochs * n_minibatches(cfg.capacity, cfg.batch_size)
        if not should_compile(cfg.compile, steps):
            return
        use_cache_dir()
        device = torch.device(cfg.device)
        threads = update_threads(self.qnet, cfg.threads, device)
        step = CompiledUpdate(self.qnet, self.opt, wait=False)
        dtype = torch.from_numpy(np.zeros(0, self.spaces.obs_dtype)).dtype
        args = step.example(cfg.batch_size, tuple(self.spaces.obs_shape),
                            torch.uint8 if dtype == torch.uint8 else torch.float32)
        cached = step.compiled.cached(args, threads)
        if cached:
            progress(f"update step: compiled before, loading it from {cache_dir()}")
        else:
            progress("compiling the update step, once, ~30 s, beside the first iterations; "
                     f"cached in {cache_dir()}")
        thread = step.start(args, threads)
        self._compiling = None if cached else thread  # a load takes a second or two

    def compiling(self) -> bool:
        """Whether the update step is being compiled (or loaded) in the background now: the
        iterations meanwhile run eagerly, on a core the compiler shares."""
        thread = getattr(self, "_compiling", None)
        return thread is not None and thread.is_alive()

    def convert(self) -> SNN:
        """θs = convert(Q(θf)), or the normalized fp32 net on D's states (DRL2SNN, FPNN-CVI);
        on a chip profile whose grid the net is not on, the net post-training quantized onto
        it (:func:`post_training`)."""
        cfg = self.cfg
        pq = self.post_training()
        if pq is not None:
            return pq.snn(neuron=cfg.neuron, timesteps=cfg.timesteps)
        net = _cpu_copy(self.qnet)
        if self.method.conversion == "qnn":
            return convert(net, profile=cfg.profile, neuron=cfg.neuron,
                           timesteps=cfg.timesteps)
        return normalize(net, self.normalization_states(), neuron=cfg.neuron,
                         timesteps=cfg.timesteps, percentile=cfg.norm_percentile)

    def post_training(self) -> PostQuantized | None:
        """The current θf quantized onto the chip profile's grid after training
        (:mod:`rivc.learn.ptq`; plain-ReLU nets calibrated on D's states), or ``None`` when the
        net trains on the chip's grid (or the profile has none). Cached until the next
        update."""
        if self._pq is None and needs_post_quantization(self.qnet, self.cfg.profile):
            net = _cpu_copy(self.qnet)
            states = self.normalization_states() if net.activation == "relu" else None
            self._pq = post_quantize(net, states, profile=self.cfg.profile,
                                     input_bounds=chip_input_bounds(
                                         self.cfg, tuple(self.spaces.obs_shape)),
                                     percentile=self.cfg.norm_percentile,
                                     activation_bits=timestep_bits(self.cfg.timesteps))
        return self._pq

    def normalization_states(self) -> torch.Tensor:
        """The states in D; before any data, standard-normal states of the observation shape
        (only the first, untrained policy is normalized on those)."""
        if len(self.buffer):
            return self.buffer.tensors()["obs"]
        gen = torch.Generator().manual_seed(derive_seed(self.cfg.seed, 0, STREAM_NORM_STATES))
        shape = tuple(self.spaces.obs_shape)
        if np.dtype(self.spaces.obs_dtype) == np.uint8:
            return torch.randint(0, 256, (256, *shape), generator=gen).float()
        return torch.randn(256, *shape, generator=gen)

    def policy(self, version: int) -> PolicyArtifact:
        self._snn = self.convert()
        if self.chip is not None:
            runtime = self.chip_policy()
        elif self.method.sampler == "snn":
            runtime = self._snn
        else:
            runtime = fpnn_runtime(_cpu_copy(self.qnet))
        return PolicyArtifact(version=version, runtime=runtime, beta=self.cfg.beta,
                              seed=derive_seed(self.cfg.seed, version, STREAM_EPISODES))

    def snn(self) -> SNN:
        if self._snn is None:
            self._snn = self.convert()
        return self._snn

    def chip_policy(self) -> Runtime | None:
        """θq as the chip's artifact (a chip's ``--runtime``; :mod:`rivc.learn.backends`), or
        ``None`` when the simulator collects."""
        if self.chip is None:
            return None
        if self._chip_policy is None:
            theta = self.post_training() or _cpu_copy(self.qnet)
            self._chip_policy = self.chip.build(theta, tuple(self.spaces.obs_shape))
        return self._chip_policy

    def agreement(self, states: np.ndarray) -> float:
        """Argmax agreement of θq with what collects the samples: the SNN, or with a chip's
        ``--runtime`` the chip's model."""
        other = self.chip_policy() if self.chip is not None else self.snn()
        return agreement_rate(_cpu_copy(self.qnet), other, torch.as_tensor(states))

    def update(self, iteration: int) -> Update:
        """θ⁻ = θf, targets once, then C epochs (docs/method.md §5 step 3)."""
        data = self.buffer.tensors(self.cfg.device)
        y = compute_targets(self.qnet, data, self.cfg)
        loss, steps = fit_targets(self.qnet, self.opt, data["obs"], data["actions"], y,
                                  epochs=self.cfg.epochs, batch_size=self.cfg.batch_size,
                                  seed=derive_seed(self.cfg.seed, iteration, STREAM_UPDATE),
                                  compile=self.cfg.compile, threads=self.cfg.threads)
        self._snn = self._chip_policy = self._pq = None
        return Update(loss=loss, steps=steps)

    def save_state(self, folder: Path) -> None:
        state = {k: v.detach().cpu().contiguous() for k, v in self.qnet.state_dict().items()}
        save_file(state, str(folder / THETA_F), metadata={"method": self.cfg.method})
        _optimizer_to_safetensors(self.opt, folder / OPTIMIZER)

    def load_state(self, folder: Path) -> None:
        path = check_regular(folder / THETA_F, "checkpoint")
        theta = load_file(str(path))
        _check_loaded(theta, self.qnet.state_dict(), path)
        self.qnet.load_state_dict(theta)
        _optimizer_from_safetensors(self.opt, folder / OPTIMIZER)
        self._snn = self._chip_policy = self._pq = None


class RSTDPLearner:
    """The learner of method ``r-stdp``: the SNN's weights, trained by R-STDP (no backprop).

    The replay D is kept for bookkeeping, but each update uses only the transitions of the
    policy version just collected (the rule is on-policy).
    """

    def __init__(self, cfg: TrainConfig, *, spaces: TaskSpaces) -> None:
        _check_resolved(cfg)
        self.cfg, self.spaces = cfg, spaces
        self.method = get_method(cfg.method)
        rc = cfg.rstdp
        obs_shape = tuple(spaces.obs_shape)
        flat = len(obs_shape) == 1
        n_in = obs_shape[0] * rc.centers if flat else int(np.prod(obs_shape))
        gen = torch.Generator().manual_seed(derive_seed(cfg.seed, STREAM_INIT))
        w = torch.rand(spaces.n_actions, n_in, generator=gen) * rc.w_init
        w = w * (rc.w_init / 2 * n_in / w.sum(1, keepdim=True))  # every action starts equal
        self.net = RSTDPNet(weight=w, encoding="grf" if flat else "rate", centers=rc.centers,
                            radius=rc.radius, timesteps=cfg.timesteps, threshold=rc.threshold,
                            neuron=cfg.neuron)
        self.buffer = ReplayBuffer(capacity=cfg.capacity, obs_shape=obs_shape,
                                   obs_dtype=spaces.obs_dtype)
        self.row_sums = self.net.weight.sum(1) if rc.scaling else None

    def policy(self, version: int) -> PolicyArtifact:
        return PolicyArtifact(version=version, runtime=self.net, beta=self.cfg.beta,
                              seed=derive_seed(self.cfg.seed, version, STREAM_EPISODES))

    def snn(self) -> RSTDPNet:
        return self.net

    def chip_policy(self) -> None:
        """None: R-STDP's net runs on the simulator."""
        return None

    def prepare(self, progress: Callable[[str], None]) -> None:
        """Nothing to prepare: the rule compiles nothing."""

    def agreement(self, states: np.ndarray) -> None:
        """None: nothing is converted, the trained network is the SNN."""
        return None

    def update(self, iteration: int) -> Update:
        """One R-STDP weight update from the iteration's episodes (:mod:`rivc.learn.rstdp`)."""
        data = self.buffer.tensors()
        mine = data["policy_version"] == iteration
        obs, actions = data["obs"][mine], data["actions"][mine]
        done = (data["terminated"][mine] | data["truncated"][mine]).numpy()
        g = returns_to_go(data["rewards"][mine].numpy(), done, self.cfg.gamma)
        modulator = torch.as_tensor((g - g.mean()) / (g.std() + 1e-8), dtype=torch.float32)
        rc = self.cfg.rstdp
        delta = rstdp_delta(self.net, obs, actions, modulator, rc)
        weight = rstdp_step(self.net.weight, delta, len(actions), lr=rc.lr, w_min=rc.w_min,
                            w_max=rc.w_max, row_sums=self.row_sums)
        self.net = dataclasses.replace(self.net, weight=weight)
        return Update(loss=None, steps=1)

    def save_state(self, folder: Path) -> None:
        save_file({"weight": self.net.weight.contiguous()}, str(folder / THETA_F),
                  metadata={"method": self.cfg.method})

    def load_state(self, folder: Path) -> None:
        path = check_regular(folder / THETA_F, "checkpoint")
        weight = load_file(str(path))["weight"]
        _check_loaded({"weight": weight}, {"weight": self.net.weight}, path)
        self.net = dataclasses.replace(self.net, weight=weight)


def make_learner(cfg: TrainConfig, *, spaces: TaskSpaces) -> Learner:
    """The learner the (resolved) config's method needs."""
    cls = RSTDPLearner if get_method(cfg.method).learner == "rstdp" else GradientLearner
    return cls(cfg, spaces=spaces)


# ------------------------------------------------------------------------- optimizer files


def _check_loaded(loaded: dict[str, torch.Tensor], model: dict[str, torch.Tensor],
                  path: Path) -> None:
    """Refuse weights loaded from ``path`` with other names, shapes or dtypes than the
    model's, or that are not finite (a ``ValueError`` naming the file and the tensor)."""
    if set(loaded) != set(model):
        raise ValueError(f"{path}: tensors {sorted(set(loaded) ^ set(model))[:3]} missing or "
                         "unexpected")
    for k, t in loaded.items():
        if t.shape != model[k].shape or t.dtype != model[k].dtype:
            raise ValueError(f"{path}: tensor {k!r} is {t.dtype} {list(t.shape)}, the "
                             f"network's is {model[k].dtype} {list(model[k].shape)}")
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise ValueError(f"{path}: tensor {k!r} holds NaN or infinite values")


def _optimizer_to_safetensors(opt: torch.optim.Optimizer, path: Path) -> None:
    import json

    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"state.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    meta = {"param_groups": json.dumps(sd["param_groups"]), "scalars": json.dumps(scalars)}
    save_file(tensors, str(path), metadata=meta)


def _optimizer_from_safetensors(opt: torch.optim.Optimizer, path: Path) -> None:
    import json

    from safetensors import safe_open

    with safe_open(str(check_regular(path, "checkpoint")), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = v
    for key, v in json.loads(meta["scalars"]).items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
