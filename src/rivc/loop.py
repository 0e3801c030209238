"""Algorithm 1 of the paper (SPEC §5), with the two sides apart.

The learner (server) and the edge (robot or simulator) meet only through :class:`Collector`:
a :class:`PolicyArtifact` goes down, a :class:`~rivc.data.rollout.Rollout` of transitions comes
up. :class:`LocalCollector` is the in-process edge; a networked one can stand in its place
without the learner knowing.

One iteration i::

    θq = Q(θf);  θs = convert(θq)                    publish θs as policy version i
    D ← D ∪ E episodes of softmax(β·P_s) by the edge  (FIFO of capacity U)
    θ⁻ = θf;  y = CVI targets for all of D            once: θ⁻ is fixed for the iteration
    C epochs: shuffle D, minibatches of B, loss ½(y − P(s,a; Q_noisy(θf)))², Adam step on θf
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from rivc.algos.cvi import cvi_targets, dqn_targets, softmax_policy, td_loss
from rivc.algos.methods import Method, get_method
from rivc.algos.rstdp import RSTDPNet, returns_to_go, rstdp_delta, rstdp_step
from rivc.config import TrainConfig
from rivc.data.buffer import ReplayBuffer
from rivc.data.rollout import Rollout, run_episodes
from rivc.envs import make_env
from rivc.nets import QNet, cnn, mlp, parse_convs
from rivc.snn import FPNN, SNN, agreement_rate, convert, default_timesteps, get_profile, normalize

# ---------------------------------------------------------------------------------- seeding


def derive_seed(seed: int, *stream: int) -> int:
    """A 63-bit seed for one stream (iteration, purpose) of run ``seed``; the one seeding rule."""
    return int(np.random.SeedSequence([seed, *stream]).generate_state(2, np.uint64)[0] >> 1)


STREAM_EPISODES, STREAM_UPDATE = 1, 2


# ------------------------------------------------------------------------------ the seam


Runtime = SNN | FPNN | RSTDPNet
"""What an edge can run: a converted SNN, R-STDP's SNN, or (FPNN-CVI only) the FPNN."""


@dataclass(frozen=True)
class PolicyArtifact:
    """A policy as the edge receives it: the runtime's data, its version, how to sample."""

    version: int
    runtime: Runtime
    """What the edge runs: the SNN θs (R-STDP's own SNN; FPNN-CVI: the FPNN itself)."""
    beta: float
    seed: int
    """Seeds this version's episodes (environment resets and action sampling)."""


class Collector(Protocol):
    """The edge side as the learner sees it."""

    def collect(self, policy: PolicyArtifact, *, n_episodes: int) -> Rollout: ...

    def close(self) -> None: ...


class SoftmaxPolicy:
    """Action sampling ``a ~ softmax(β·P(s, ·))`` (paper Eq. 9; no ε-greedy), or argmax when
    ``greedy``. ``p_fn`` maps observations ``[M, ...]`` to ``P`` ``[M, A]``: an SNN, a QNN.

    Each episode samples from its own generator, seeded by ``episode_seeds[j]``, so an
    episode's actions depend only on its seed and the policy — not on which other episodes
    ran beside it (in lockstep here, or on other edges over the network).
    """

    def __init__(self, p_fn: Callable[[torch.Tensor], torch.Tensor], *, beta: float,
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


def episode_seeds(policy_seed: int, n_episodes: int) -> tuple[list[int], list[int]]:
    """(environment reset seeds, action-sampling seeds) of a policy version's episodes."""
    rng = np.random.default_rng(policy_seed)
    resets = rng.integers(0, 2**31 - 1, size=n_episodes).tolist()
    actions = rng.integers(0, 2**62, size=n_episodes).tolist()
    return resets, actions


class LocalCollector:
    """An in-process edge: ``n_envs`` copies of the task run in lockstep with the SNN policy."""

    def __init__(self, *, env_id: str, horizon: int, n_envs: int, env_options=()) -> None:
        self.envs = [make_env(env_id, horizon=horizon, options=env_options)
                     for _ in range(n_envs)]

    def spaces(self) -> tuple[tuple[int, ...], int, str]:
        """(observation shape, number of actions, observation dtype): all the learner knows of
        the task."""
        space = self.envs[0].observation_space
        return space.shape, int(self.envs[0].action_space.n), str(np.dtype(space.dtype))

    def collect(self, policy: PolicyArtifact, *, n_episodes: int) -> Rollout:
        resets, actions = episode_seeds(policy.seed, n_episodes)
        act = SoftmaxPolicy(policy.runtime, beta=policy.beta, episode_seeds=actions)
        return run_episodes(self.envs, act, seeds=resets, policy_version=policy.version)

    def close(self) -> None:
        for env in self.envs:
            env.close()


# ------------------------------------------------------------------------------ learner


@torch.no_grad()
def compute_targets(qnet: QNet, data: dict[str, torch.Tensor], cfg: TrainConfig,
                    chunk: int | None = None) -> torch.Tensor:
    """Targets ``y`` for all of D with θ⁻ = the current θf (no noise), SPEC §3.

    CVI with α (``rivc``, ``rivc-no-quant``, ``fpnn-cvi``), CVI with α = 0 (``rivc-no-gio``),
    or the DQN max target (``drl2snn``), as the config's method says. D goes through the
    network in chunks (default: about 2^24 input values, e.g. 792 camera frames).
    """
    method = get_method(cfg.method)
    alpha = cfg.alpha if method.gio else 0.0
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
            terminated=data["terminated"][sl], alpha=alpha, beta=cfg.beta, gamma=cfg.gamma,
        ))
    return torch.cat(ys)


def n_minibatches(n: int, batch_size: int) -> int:
    """``round(|D| / B)`` minibatches an epoch, at least one (Algorithm 1)."""
    return max(1, round(n / batch_size))


def fit_targets(qnet: QNet, opt: torch.optim.Optimizer, obs: torch.Tensor,
                actions: torch.Tensor, y: torch.Tensor, *, epochs: int, batch_size: int,
                seed: int) -> tuple[float, int]:
    """C epochs of minibatch regression of ``P(s, a; Q_noisy(θf))`` on fixed ``y``.

    ``seed`` drives the shuffles and the weight noise. Returns the mean loss over every step
    and the number of gradient steps.
    """
    n = len(y)
    device = obs.device
    rng = np.random.default_rng(seed)
    if device.type == "cpu":
        noise_gen = rng  # numpy's generator is ~3x faster than torch's on the CPU
    else:
        noise_gen = torch.Generator(device=device).manual_seed(seed)
    total, steps = torch.zeros((), device=device), 0
    for _ in range(epochs):
        perm = torch.as_tensor(rng.permutation(n), device=device)
        for k in range(n_minibatches(n, batch_size)):
            idx = perm[k * batch_size : (k + 1) * batch_size]
            p = qnet(obs[idx], noise=True, generator=noise_gen)
            loss = td_loss(y[idx], p.gather(1, actions[idx, None]).squeeze(1))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.detach()
            steps += 1
    return float(total) / max(steps, 1), steps


def input_scale(obs_dtype: str) -> float:
    """1/255 for uint8 camera frames (the first layer reads intensities in [0, 1]), else 1."""
    return 1.0 / 255.0 if np.dtype(obs_dtype) == np.uint8 else 1.0


def build_net(cfg: TrainConfig, obs_shape: tuple[int, ...], n_actions: int,
              obs_dtype: str = "float32") -> QNet:
    """The network the config's method trains: a k-bit QNN, or fp32 (k = 32).

    Flat observations get the MLP (``cfg.hidden``), images ``[C, H, W]`` the CNN
    (``cfg.convs``, then ``cfg.hidden``).
    """
    method = get_method(cfg.method)
    kw = dict(bits=cfg.bits if method.quantized else 32, sigma=cfg.sigma,
              activation=method.activation, input_scale=input_scale(obs_dtype),
              input_bias=method.input_bias)
    if len(obs_shape) == 1:
        return mlp(obs_shape[0], cfg.hidden, n_actions, **kw)
    if len(obs_shape) == 3:
        return cnn(tuple(obs_shape), n_actions, convs=parse_convs(cfg.convs),
                   hidden=cfg.hidden, **kw)
    raise ValueError(f"observations must be flat [D] or images [C, H, W], got shape {obs_shape}")


def chip_timesteps(cfg: TrainConfig) -> int:
    """SNN timesteps: the config's, else ``2^k − 1`` for the config's bits (and the chip's).

    fp32 methods use the same chip timesteps as the k-bit ones, so that only the training
    differs between methods.
    """
    if cfg.timesteps is not None:
        return cfg.timesteps
    chip_bits = get_profile(cfg.profile).activation_bits
    return default_timesteps(cfg.bits if chip_bits is None else min(cfg.bits, chip_bits))


class Learner:
    """The server side: θf, its optimizer, the replay D, conversion and the update."""

    def __init__(self, cfg: TrainConfig, *, obs_shape: tuple[int, ...], n_actions: int,
                 obs_dtype: str = "float32") -> None:
        self.cfg = cfg
        self.method: Method = get_method(cfg.method)
        torch.manual_seed(derive_seed(cfg.seed, 0))
        self.obs_shape = tuple(obs_shape)
        self.obs_dtype = str(np.dtype(obs_dtype))
        self.qnet = build_net(cfg, obs_shape, n_actions, self.obs_dtype)
        self.qnet.to(cfg.device)
        self.opt = torch.optim.Adam(self.qnet.parameters(), lr=cfg.lr, fused=True)
        self.buffer = ReplayBuffer(capacity=cfg.capacity, obs_shape=obs_shape,
                                   obs_dtype=self.obs_dtype)

    def snn(self) -> SNN:
        """θs = convert(Q(θf)), or the normalized fp32 net on D's states (DRL2SNN, FPNN-CVI)."""
        cfg, net = self.cfg, _cpu_copy(self.qnet)
        if self.method.conversion == "qnn":
            return convert(net, profile=cfg.profile, neuron=cfg.neuron,
                           timesteps=chip_timesteps(cfg))
        return normalize(net, self.normalization_states(), neuron=cfg.neuron,
                         timesteps=chip_timesteps(cfg), percentile=cfg.norm_percentile)

    def normalization_states(self) -> torch.Tensor:
        """The states in D; before any data, standard-normal states of the observation shape
        (only the first, untrained policy is normalized on those)."""
        if len(self.buffer):
            return self.buffer.tensors()["obs"]
        gen = torch.Generator().manual_seed(derive_seed(self.cfg.seed, 0, 3))
        if np.dtype(self.obs_dtype) == np.uint8:
            return torch.randint(0, 256, (256, *self.obs_shape), generator=gen).float()
        return torch.randn(256, *self.obs_shape, generator=gen)

    def policy(self, version: int) -> tuple[PolicyArtifact, SNN]:
        """Policy ``version`` for the edge, and the SNN θs (the same unless FPNN-CVI)."""
        snn = self.snn()
        runtime = snn if self.method.sampler == "snn" else FPNN.from_net(_cpu_copy(self.qnet))
        artifact = PolicyArtifact(version=version, runtime=runtime, beta=self.cfg.beta,
                                  seed=derive_seed(self.cfg.seed, version, STREAM_EPISODES))
        return artifact, snn

    def agreement(self, snn: SNN, states: np.ndarray) -> float:
        return agreement_rate(_cpu_copy(self.qnet), snn, torch.as_tensor(states))

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """θf, for checkpoints."""
        return {k: v.detach().cpu().contiguous() for k, v in self.qnet.state_dict().items()}

    def load_state_tensors(self, state: dict[str, torch.Tensor]) -> None:
        self.qnet.load_state_dict(state)

    def update(self, iteration: int) -> tuple[float, int]:
        """θ⁻ = θf, targets once, then C epochs (SPEC §5 step 3)."""
        data = self.buffer.tensors(self.cfg.device)
        y = compute_targets(self.qnet, data, self.cfg)
        return fit_targets(self.qnet, self.opt, data["obs"], data["actions"], y,
                           epochs=self.cfg.epochs, batch_size=self.cfg.batch_size,
                           seed=derive_seed(self.cfg.seed, iteration, STREAM_UPDATE))


class RSTDPLearner:
    """The learner of method ``r-stdp``: the SNN's weights, trained by R-STDP (no backprop).

    Same interface as :class:`Learner`; the replay D is kept for bookkeeping, but each update
    uses only the transitions of the policy version just collected (the rule is on-policy).
    """

    def __init__(self, cfg: TrainConfig, *, obs_shape: tuple[int, ...], n_actions: int,
                 obs_dtype: str = "float32") -> None:
        self.cfg = cfg
        self.method = get_method(cfg.method)
        rc = cfg.rstdp
        flat = len(obs_shape) == 1
        n_in = obs_shape[0] * rc.centers if flat else int(np.prod(obs_shape))
        gen = torch.Generator().manual_seed(derive_seed(cfg.seed, 0))
        w = torch.rand(n_actions, n_in, generator=gen) * rc.w_init
        w = w * (rc.w_init / 2 * n_in / w.sum(1, keepdim=True))  # every action starts equal
        self.net = RSTDPNet(weight=w,
                            encoding="grf" if flat else "rate", centers=rc.centers,
                            radius=rc.radius, timesteps=chip_timesteps(cfg),
                            threshold=rc.threshold, neuron=cfg.neuron)
        self.buffer = ReplayBuffer(capacity=cfg.capacity, obs_shape=obs_shape,
                                   obs_dtype=np.dtype(obs_dtype))
        self.opt = None
        self.row_sums = self.net.weight.sum(1) if rc.scaling else None

    def snn(self) -> RSTDPNet:
        return self.net

    def policy(self, version: int) -> tuple[PolicyArtifact, RSTDPNet]:
        artifact = PolicyArtifact(version=version, runtime=self.net, beta=self.cfg.beta,
                                  seed=derive_seed(self.cfg.seed, version, STREAM_EPISODES))
        return artifact, self.net

    def agreement(self, snn, states: np.ndarray) -> None:
        """None: nothing is converted, the trained network is the SNN."""
        return None

    def update(self, iteration: int) -> tuple[None, int]:
        """One R-STDP weight update from the iteration's episodes (``rivc.algos.rstdp``)."""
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
        return None, 1

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return {"weight": self.net.weight.contiguous()}

    def load_state_tensors(self, state: dict[str, torch.Tensor]) -> None:
        self.net = dataclasses.replace(self.net, weight=state["weight"])


def make_learner(cfg: TrainConfig, *, obs_shape: tuple[int, ...], n_actions: int,
                 obs_dtype: str = "float32") -> Learner | RSTDPLearner:
    """The learner the config's method needs."""
    cls = RSTDPLearner if get_method(cfg.method).learner == "rstdp" else Learner
    return cls(cfg, obs_shape=obs_shape, n_actions=n_actions, obs_dtype=obs_dtype)


def _cpu_copy(qnet: QNet) -> QNet:
    if next(qnet.parameters()).device.type == "cpu":
        return qnet
    import copy

    return copy.deepcopy(qnet).cpu()


# ------------------------------------------------------------------------------ iteration


def run_iteration(learner: Learner | RSTDPLearner, collector: Collector, iteration: int) -> dict:
    """One pass of Algorithm 1; returns the iteration's metrics row (SPEC §5 log)."""
    cfg = learner.cfg
    t0 = time.perf_counter()
    artifact, snn = learner.policy(iteration)
    t1 = time.perf_counter()
    rollout = collector.collect(artifact, n_episodes=cfg.episodes)
    t2 = time.perf_counter()
    learner.buffer.add(rollout.transitions)
    agreement = learner.agreement(snn, rollout.transitions.obs)
    t3 = time.perf_counter()
    loss, steps = learner.update(iteration)
    t4 = time.perf_counter()
    returns = np.asarray(rollout.episode_returns, dtype=np.float64)
    network = collector.iteration_stats() if hasattr(collector, "iteration_stats") else {}
    return network | {
        "iteration": iteration,
        "policy_version": artifact.version,
        "reward_mean": float(returns.mean()),
        "reward_std": float(returns.std()),
        "episodes": len(returns),
        "samples": len(rollout.transitions),
        "buffer_size": len(learner.buffer),
        "agreement": agreement,
        "loss": loss,
        "grad_steps": steps,
        "convert_s": t1 - t0,
        "collect_s": t2 - t1,
        "agreement_s": t3 - t2,
        "update_s": t4 - t3,
        "grad_steps_per_s": steps / max(t4 - t3, 1e-9),
    }


def format_row(row: dict, total: int) -> str:
    agree = "  n/a" if row["agreement"] is None else f"{row['agreement']:.3f}"
    loss = "     n/a" if row["loss"] is None else f"{row['loss']:8.4f}"
    return (
        f"iter {row['iteration'] + 1:>3}/{total}  "
        f"reward {row['reward_mean']:6.1f} ± {row['reward_std']:5.1f}  "
        f"agree {agree}  loss {loss}  "
        f"collect {row['collect_s']:5.2f}s  convert {row['convert_s']:5.3f}s  "
        f"update {row['update_s']:5.2f}s ({row['grad_steps_per_s']:.0f} steps/s)"
    )


ProgressFn = Callable[[str], None]
