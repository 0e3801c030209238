"""``rivc eval``: episodes with a run's saved SNN policy and with the QNN it was converted from."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from rivc.algos.methods import get_method
from rivc.algos.rstdp import RSTDPNet
from rivc.config import TrainConfig
from rivc.data.rollout import run_episodes
from rivc.envs import make_env
from rivc.envs.baselines import STILL_ACTION, reference_returns
from rivc.loop import SoftmaxPolicy, build_net, derive_seed
from rivc.nets import QNet
from rivc.run import CONFIG, POLICY, latest_checkpoint
from rivc.snn import SNN, agreement_rate
from rivc.snn.core import read_safetensors_metadata


def load_policy(path: Path) -> SNN | RSTDPNet:
    """A saved policy file: ``rivc-snn`` (converted SNN) or ``rivc-rstdp`` (R-STDP's SNN)."""
    data = Path(path).read_bytes()
    fmt = read_safetensors_metadata(data).get("format")
    if fmt == "rivc-rstdp":
        return RSTDPNet.from_bytes(data)
    return SNN.from_bytes(data)


def load_run(run_dir: Path) -> tuple[TrainConfig, SNN | RSTDPNet, QNet | None]:
    """The config, the saved SNN policy and the QNN (θf of the last checkpoint) of a run;
    ``None`` for the QNN of an R-STDP run (it trains the SNN itself)."""
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG).exists():
        raise ValueError(f"{run_dir} is not a run directory (no {CONFIG})")
    cfg = TrainConfig.from_dict(json.loads((run_dir / CONFIG).read_text()))
    if not (run_dir / POLICY).exists():
        raise ValueError(f"{run_dir} has no {POLICY} yet (no iteration completed)")
    snn = load_policy(run_dir / POLICY)
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise ValueError(f"{run_dir} has no checkpoint yet (no iteration completed)")
    if get_method(cfg.method).learner == "rstdp":
        return cfg, snn, None
    state = load_file(str(ckpt / "theta_f.safetensors"))
    env = make_env(cfg.env, horizon=cfg.horizon, options=cfg.env_options)
    space = env.observation_space
    qnet = build_net(cfg, space.shape, int(env.action_space.n), str(np.dtype(space.dtype)))
    env.close()
    qnet.load_state_dict(state)
    return cfg, snn, qnet


def _summary(returns: list[float]) -> dict:
    r = np.asarray(returns)
    return {"mean": float(r.mean()), "std": float(r.std()), "returns": [float(x) for x in r]}


def evaluate(run_dir: Path, *, episodes: int = 10, seed: int = 12345,
             greedy: bool = False) -> dict:
    """Run ``episodes`` episodes with the SNN and with the QNN policy (same episode seeds)."""
    cfg, snn, qnet = load_run(run_dir)
    env = make_env(cfg.env, horizon=cfg.horizon, options=cfg.env_options)
    seeds = np.random.default_rng(seed).integers(0, 2**31 - 1, size=episodes).tolist()
    out = {}
    states = None
    for name, p_fn in (("snn", snn), ("qnn", qnet)):
        if p_fn is None:
            continue
        act = SoftmaxPolicy(p_fn, beta=cfg.beta, greedy=greedy,
                            episode_seeds=[derive_seed(seed, 1, j) for j in range(episodes)])
        ro = run_episodes([env], act, seeds=seeds)
        out[name] = _summary(ro.episode_returns)
        if name == "snn":
            states = ro.transitions.obs
    env.close()
    out["states"] = len(states)
    out["agreement"] = (None if qnet is None
                        else agreement_rate(qnet, snn, torch.as_tensor(states)))
    if cfg.env in STILL_ACTION:  # image tasks: what random moves and standing still score
        out["reference"] = reference_returns(cfg.env, horizon=cfg.horizon, episodes=episodes,
                                             seed=seed, options=cfg.env_options)
    return out
