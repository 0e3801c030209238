"""What collecting with the Akida engine costs against rivc's SNN simulator, per iteration.

The same θq (a chip-grid QNN of the chosen preset, random weights) as the two behaviour policies
of ``rivc train``: the converted SNN (``--runtime sim``) and its Akida model
(``--runtime akida``, the engine in software on the CPU). For each, the time to build the
policy from θq (conversion; Akida: plan + model + .fbz bytes) and to collect one iteration's E
episodes in lockstep, interleaved over ``--rounds`` rounds (medians). Also the argmax agreement
of each with θq on the collected states.

    python benchmarks/akida_runtime.py [--preset cartpole-quick] [--rounds 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from rivc.envs import make_env
from rivc.learn.akida import to_policy
from rivc.learn.config import preset, resolve
from rivc.learn.convert import agreement_rate, convert
from rivc.learn.learners import build_net
from rivc.runtime.collector import env_spaces
from rivc.runtime.rollout import run_episodes
from rivc.runtime.sampler import SoftmaxPolicy
from rivc.seeding import episode_seeds


def collect(cfg, policy, envs, seed: int):
    seeds, action_seeds = episode_seeds(seed, cfg.episodes)
    act = SoftmaxPolicy(policy, beta=cfg.beta, episode_seeds=action_seeds)
    return run_episodes(envs, act, seeds=seeds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="cartpole-quick")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = resolve(preset(args.preset, profile="akd1000"))
    envs = [make_env(cfg.env, horizon=cfg.horizon) for _ in range(cfg.episodes)]
    torch.manual_seed(0)
    qnet = build_net(cfg, env_spaces(envs[0]))
    for layer in qnet.layers:  # a net with distinct actions (a fresh one ties everywhere)
        torch.nn.init.normal_(layer.weight)
    obs_shape = tuple(env_spaces(envs[0]).obs_shape)
    build = {"sim": lambda: convert(qnet, profile=cfg.profile, neuron=cfg.neuron,
                                    timesteps=cfg.timesteps),
             "akida": lambda: to_policy(qnet, obs_shape)}
    times: dict[str, dict[str, list[float]]] = {k: {"build": [], "collect": []} for k in build}
    agree = {}
    for r in range(args.rounds):
        for name, make in build.items():
            t0 = time.perf_counter()
            policy = make()
            t1 = time.perf_counter()
            ro = collect(cfg, policy, envs, seed=r)
            t2 = time.perf_counter()
            times[name]["build"].append(t1 - t0)
            times[name]["collect"].append(t2 - t1)
            agree[name] = agreement_rate(qnet, policy, torch.as_tensor(ro.transitions.obs))
    med = {k: {p: statistics.median(v) for p, v in d.items()} for k, d in times.items()}
    print(f"{args.preset}, profile akd1000, {cfg.episodes} episodes per iteration, "
          f"{args.rounds} interleaved rounds (medians), torch threads {args.threads}")
    for name, m in med.items():
        print(f"  {name:<6} build {m['build'] * 1e3:8.2f} ms   collect {m['collect']:7.3f} s   "
              f"agreement with θq {agree[name]:.3f}")
    extra = (med["akida"]["build"] + med["akida"]["collect"]) - (
        med["sim"]["build"] + med["sim"]["collect"])
    ratio = med["akida"]["collect"] / med["sim"]["collect"]
    print(f"akida / sim collection time: {ratio:.2f}x; extra time per iteration with the "
          f"engine: {extra * 1e3:+.1f} ms")


if __name__ == "__main__":
    main()
