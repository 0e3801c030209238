"""Where the compiled update step's time goes: its pieces timed alone, in one process.

The CartPole MLP 4-256-256-2 at B = 32 on one torch thread: the eight matrix products of a
step (forward, dL/dW and dL/dx of the three layers), ATen's ``tanh`` of the three weights,
Adam's fused kernel, the compiled graph alone, and ``fit_targets`` per step with the compiled
and the eager step. Each figure is the best of 5 repeats (docs/performance.md, "Steps per
second").

    python benchmarks/update_step_parts.py
"""

from __future__ import annotations

import time

import torch

from rivc.learn.fused import CompiledUpdate, DirectAdam
from rivc.learn.learners import fit_targets
from rivc.learn.nets import mlp

B = 32


def best_us(fn, n: int = 2000) -> float:
    for _ in range(50):
        fn()
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def main() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    x1, x2, g2, g3 = torch.rand(B, 4), torch.rand(B, 256), torch.randn(B, 256), torch.randn(B, 2)
    w1, w2, w3 = torch.randn(256, 4), torch.randn(256, 256), torch.randn(2, 256)

    def products():
        return (x2 @ w2.t(), g2.t().mm(x2), g2.mm(w2), x1 @ w1.t(), g2.t().mm(x1),
                x2 @ w3.t(), g3.t().mm(x2), g3.mm(w3))

    big = best_us(lambda: x2 @ w2.t())
    print(f"matrix products of a step: {best_us(products):7.1f} us "
          f"(32x256x256: {big:.1f} us, {2 * B * 256 * 256 / big / 1e3:.1f} GFLOP/s)")
    ws = [w1, w2, w3]
    tanh = best_us(lambda: [torch.tanh(w) for w in ws])
    mul = best_us(lambda: [w * w for w in ws])
    print(f"tanh of the three weights: {tanh:7.1f} us ({tanh / mul:.1f}x a multiplication)")
    net = mlp(4, (256, 256), 2, bits=4)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
    for p in net.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    adam, grads = DirectAdam(opt), [torch.randn_like(p) for p in net.parameters()]
    print(f"Adam's fused kernel:       {best_us(lambda: adam.step(grads)):7.1f} us")
    step = CompiledUpdate(net, opt, wait=True)
    args = step.example(B, (4,), torch.float32)
    graph = step.compiled.artifact(args, wait=True)
    print(f"the compiled graph alone:  {best_us(lambda: graph(*args), 1000):7.1f} us")
    n = 10_000
    obs, actions, y = torch.randn(n, 4), torch.randint(0, 2, (n,)), torch.randn(n)
    for setting in ("on", "off"):
        net = mlp(4, (256, 256), 2, bits=4)
        opt = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
        fit_targets(net, opt, obs, actions, y, epochs=1, batch_size=B, seed=0, compile=setting)
        t0 = time.perf_counter()
        _, steps = fit_targets(net, opt, obs, actions, y, epochs=2, batch_size=B, seed=1,
                               compile=setting)
        dt = time.perf_counter() - t0
        print(f"fit_targets, compile={setting}: {dt / steps * 1e6:7.1f} us a step "
              f"({steps / dt:.0f} steps/s)")


if __name__ == "__main__":
    main()
