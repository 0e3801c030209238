"""Update steps per second: the compiled step against the eager loop, same θf.

Three contenders run the same C epochs of ``fit_targets`` (noisy Q(W), P, TD loss, backward,
Adam) on the same random replay, from the same θf:

- ``v0.2 loop``: the update loop as rivc 0.2 ran it (numpy noise drawn per layer per step on
  the learner's thread, autograd, no denormal flush) — the baseline;
- ``eager``: ``fit_targets(compile="off")``: autograd, the noise of :mod:`rivc.learn.draws`
  computed by ATen, denormals flushed;
- ``compiled, tanh on 1 thread``: the compiled step with its tanh θf
  on the step's one thread (``RIVC_ELEMENTWISE_THREADS=1``);
- ``compiled``: ``fit_targets(compile="on")``: the step of :mod:`rivc.learn.fused`, its noise
  drawn inside the graph, tanh θf on two threads where there are two cores.

Contenders are interleaved over ``--rounds`` rounds (this machine's speed swings between
rounds); the medians, the ranges and the ratios against the baseline are printed, and the
script checks that eager and compiled end at the same θf bit for bit (the v0.2 loop draws
its noise from numpy, so its θf is another). Compilation happens in a warm-up before the
timed rounds (its time is printed: a load from rivc's cache when compiled before).

    python benchmarks/update_step.py [--net mlp|cnn|quick-cnn|all] [--rounds 5] [--steps 1000]
        [--threads N] [--device cpu]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from rivc.learn.cvi import td_loss
from rivc.learn.fused import ELEMENTWISE_ENV, elementwise_threads
from rivc.learn.learners import fit_targets, n_minibatches
from rivc.learn.nets import cnn, mlp
from rivc.runtime.inputs import InputEncoding

NETS = {
    "mlp": ("CartPole MLP 4-256-256-2", lambda: mlp(4, (256, 256), 2, bits=4), (4,), 2),
    "quick-cnn": ("visual-servo-quick CNN 8x8s4,16x4s2,64",
                  lambda: cnn((3, 84, 84), 5, convs=((8, 8, 4), (16, 4, 2)), hidden=(64,),
                              bits=4, inputs=InputEncoding(scale=1 / 255)), (3, 84, 84), 5),
    "cnn": ("paper CNN (84x84x3, FC 256-256)",
            lambda: cnn((3, 84, 84), 5, bits=4, inputs=InputEncoding(scale=1 / 255)),
            (3, 84, 84), 5),
}


def v02_loop(qnet, opt, obs, actions, y, *, epochs, batch_size, seed, compile=None):
    """rivc 0.2's fit_targets, kept here as the baseline."""
    n = len(y)
    rng = np.random.default_rng(seed)
    total, steps = torch.zeros(()), 0
    for _ in range(epochs):
        perm = torch.as_tensor(rng.permutation(n))
        for k in range(n_minibatches(n, batch_size)):
            idx = perm[k * batch_size : (k + 1) * batch_size]
            p = qnet(obs[idx], noise=True, generator=rng)
            loss = td_loss(y[idx], p.gather(1, actions[idx, None]).squeeze(1))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.detach()
            steps += 1
    return float(total) / max(steps, 1), steps


def compiled_one_thread(*args, **kw):
    """``fit_targets(compile="on")`` with tanh θf on one thread, as before
    :func:`rivc.learn.fused.elementwise_threads` (``RIVC_ELEMENTWISE_THREADS=1``)."""
    was = os.environ.get(ELEMENTWISE_ENV)
    os.environ[ELEMENTWISE_ENV] = "1"
    try:
        return fit_targets(*args, **kw)
    finally:
        if was is None:
            del os.environ[ELEMENTWISE_ENV]
        else:
            os.environ[ELEMENTWISE_ENV] = was


CONTENDERS = {"v0.2 loop": (v02_loop, None), "eager": (fit_targets, "off"),
              "compiled, tanh on 1 thread": (compiled_one_thread, "on"),
              "compiled": (fit_targets, "on")}


def data(obs_shape, n_actions, n, device):
    g = torch.Generator().manual_seed(0)
    obs = (torch.randint(0, 256, (n, *obs_shape), generator=g).to(torch.uint8)
           if len(obs_shape) == 3 else torch.randn(n, *obs_shape, generator=g))
    actions = torch.randint(0, n_actions, (n,), generator=g)
    y = torch.randn(n, generator=g)
    return obs.to(device), actions.to(device), y.to(device)


def run(name, make, batch, device, seed):
    fn, compile = CONTENDERS[name]
    torch.manual_seed(0)
    net = make().to(device)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
    obs, actions, y = batch
    kw = {} if compile is None else {"compile": compile}
    t0 = time.perf_counter()
    _, steps = fn(net, opt, obs, actions, y, epochs=1, batch_size=32, seed=seed, **kw)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    dt = time.perf_counter() - t0
    return steps / dt, [p.detach().cpu().clone() for p in net.parameters()]


def bench(key, args, device):
    title, make, obs_shape, n_actions = NETS[key]
    batch = data(obs_shape, n_actions, 32 * args.steps, device)
    warm = data(obs_shape, n_actions, 32 * 20, device)
    t0 = time.perf_counter()
    for name in CONTENDERS:  # compiles (or loads the compiled step from the cache)
        run(name, make, warm, device, seed=1)
    warm_s = time.perf_counter() - t0
    print(f"\n## {title}, B = 32, 4-bit, noise on, {args.steps} steps per round, "
          f"{torch.get_num_threads()} thread(s), {device}  (warm-up {warm_s:.1f} s)")
    rates = {name: [] for name in CONTENDERS}
    final = {}
    for _ in range(args.rounds):
        for name in CONTENDERS:
            r, theta = run(name, make, batch, device, seed=0)
            rates[name].append(r)
            final[name] = theta
    base = statistics.median(rates["v0.2 loop"])
    print("| contender | steps/s (median) | range | ratio to v0.2 |")
    print("|---|---|---|---|")
    for name, rs in rates.items():
        med = statistics.median(rs)
        print(f"| {name} | {med:.0f} | {min(rs):.0f}–{max(rs):.0f} | {med / base:.2f}× |")
    one = statistics.median(rates["compiled, tanh on 1 thread"])
    print(f"compiled with tanh on {elementwise_threads()} thread(s) (this machine's "
          f"default) / on 1: {statistics.median(rates['compiled']) / one:.2f}×")
    same = all(torch.equal(a, b) for name in CONTENDERS if name != "v0.2 loop"
               for a, b in zip(final["eager"], final[name]))
    print(f"θf(compiled) == θf(eager) bit for bit after the epoch: {same}")
    if not same:
        raise SystemExit("the compiled step's θf differs from the eager step's")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--net", choices=(*NETS, "all"), default="all")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=1000, help="gradient steps per round (MLP; "
                    "the CNNs take a tenth)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads [default: torch's]")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    steps = args.steps
    for key in (NETS if args.net == "all" else (args.net,)):
        args.steps = steps if key == "mlp" else max(20, steps // 10)
        bench(key, args, device)


if __name__ == "__main__":
    main()
