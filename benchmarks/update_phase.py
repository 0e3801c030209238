"""Time the update phase of Algorithm 1 against a naive implementation of the same step.

Both run C epochs of minibatch CVI updates on the same replay D (real CartPole transitions
from a random policy), from the same θf, with the same shuffles and weight noise:

- rivc:  targets y computed once for all of D (θ⁻ is fixed for the iteration, docs/method.md §3);
- naive: a frozen copy θ⁻ evaluated on s and s' of every minibatch to recompute y.

Prints both times, the gradient steps per second and the ratio, and checks that both end at
the same θf (the speed-up changes nothing that is learned).

    python benchmarks/update_phase.py [--samples 5000] [--epochs 3] [--batch-size 32]
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from rivc.envs import make_env
from rivc.learn.buffer import ReplayBuffer
from rivc.learn.config import preset
from rivc.learn.cvi import cvi_targets, td_loss
from rivc.learn.learners import compute_targets, fit_targets, n_minibatches
from rivc.learn.nets import mlp
from rivc.runtime.rollout import run_episodes


def replay(samples: int, seed: int) -> dict[str, torch.Tensor]:
    env = make_env("CartPole-v1", horizon=100)
    rng = np.random.default_rng(seed)
    buf = ReplayBuffer(capacity=samples, obs_shape=(4,))
    while len(buf) < samples:
        ro = run_episodes([env], lambda o, _: rng.integers(0, 2, len(o)),
                          seeds=rng.integers(0, 2**31, 20).tolist())
        buf.add(ro.transitions)
    return buf.tensors()


def naive_update(qnet, opt, data, cfg, *, seed: int) -> tuple[float, int]:
    """Algorithm 1 step 3 as one would first write it: targets per minibatch from θ⁻."""
    target = copy.deepcopy(qnet)
    n = len(data["actions"])
    rng = np.random.default_rng(seed)
    total, steps = 0.0, 0
    for _ in range(cfg.epochs):
        perm = torch.as_tensor(rng.permutation(n))
        for k in range(n_minibatches(n, cfg.batch_size)):
            idx = perm[k * cfg.batch_size : (k + 1) * cfg.batch_size]
            with torch.no_grad():
                y = cvi_targets(p_next=target(data["next_obs"][idx]),
                                p_now=target(data["obs"][idx]), actions=data["actions"][idx],
                                rewards=data["rewards"][idx],
                                terminated=data["terminated"][idx], alpha=cfg.alpha,
                                beta=cfg.beta, gamma=cfg.gamma)
            p = qnet(data["obs"][idx], noise=True, generator=rng)
            loss = td_loss(y, p.gather(1, data["actions"][idx, None]).squeeze(1))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach())
            steps += 1
    return total / steps, steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=5000, help="|D| (the paper's U = 5000)")
    ap.add_argument("--epochs", type=int, default=3, help="C")
    ap.add_argument("--batch-size", type=int, default=32, help="B")
    ap.add_argument("--bits", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = preset("paper", epochs=args.epochs, batch_size=args.batch_size, bits=args.bits)
    data = replay(args.samples, args.seed)

    def fresh():
        torch.manual_seed(args.seed)
        net = mlp(4, cfg.hidden, 2, bits=cfg.bits, sigma=cfg.sigma)
        return net, torch.optim.Adam(net.parameters(), lr=cfg.lr, fused=True)

    results = {}
    for name in ("naive", "rivc"):
        net, opt = fresh()
        t0 = time.perf_counter()
        if name == "rivc":
            y = compute_targets(net, data, cfg)
            loss, steps = fit_targets(net, opt, data["obs"], data["actions"], y,
                                      epochs=cfg.epochs, batch_size=cfg.batch_size,
                                      seed=args.seed)
        else:
            loss, steps = naive_update(net, opt, data, cfg, seed=args.seed)
        dt = time.perf_counter() - t0
        results[name] = (dt, steps, loss, [p.detach().clone() for p in net.parameters()])
        print(f"{name:>5}: {dt:7.2f} s  {steps} steps  {steps / dt:7.1f} steps/s  "
              f"mean loss {loss:.5f}")
    drift = max(float((a - b).abs().max())
                for a, b in zip(results["naive"][3], results["rivc"][3]))
    print(f"max |θf(naive) − θf(rivc)| after the update: {drift:.2e}")
    print(f"speed-up (naive time / rivc time): {results['naive'][0] / results['rivc'][0]:.2f}x")


if __name__ == "__main__":
    main()
