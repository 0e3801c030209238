"""Wall time per iteration over the network against the in-process loop, same preset.

Runs `rivc train` (in-process) and `rivc serve` + N `rivc edge` processes over loopback with
the same config, and prints the wall time per iteration of each (from metrics: collect +
convert + agreement + update), their ratio, the policy artifact size and the sample upload
rate (bytes received by the learner per second of collection).

The two are interleaved over ``--rounds`` rounds; medians and ranges.

    python benchmarks/network_overhead.py [--preset cartpole-quick] [--iterations 5]
        [--epochs 2] [--edges 1] [--rounds 3]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from rivc.learn.config import preset, resolve
from rivc.learn.convert import convert
from rivc.learn.learners import build_net
from rivc.learn.run import read_metrics
from rivc.runtime.collector import TaskSpaces


def rivc(*args) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rivc.cli", *map(str, args)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def per_iteration(rows: list[dict]) -> float:
    return sum(r["collect_s"] + r["convert_s"] + r["agreement_s"] + r["update_s"]
               for r in rows) / len(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="cartpole-quick")
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=2, help="small C: collection-dominated")
    ap.add_argument("--edges", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    cfg = preset(args.preset, iterations=args.iterations, epochs=args.epochs)
    common = ["--preset", args.preset, "--iterations", args.iterations, "--epochs",
              args.epochs, "--quiet"]
    local_t, net_t, same, uploads = [], [], [], []
    for _ in range(args.rounds):  # interleaved: in-process, then network, each round
        lr, nr = one_round(cfg, common, args.edges)
        local_t.append(per_iteration(lr))
        net_t.append(per_iteration(nr))
        same.append([r["samples"] for r in lr] == [r["samples"] for r in nr])
        uploads.append(sum(r["bytes_in"] for r in nr) / sum(r["collect_s"] for r in nr))
    qnet = build_net(resolve(cfg), TaskSpaces((4,), "float32", 2))
    size = len(convert(qnet, timesteps=15).to_bytes())
    ratios = [n / a for n, a in zip(net_t, local_t)]
    med = statistics.median
    print(f"in-process: {med(local_t):.3f} s/iteration (median of {args.rounds}; "
          f"{min(local_t):.3f}–{max(local_t):.3f})")
    print(f"network ({args.edges} edge): {med(net_t):.3f} s/iteration "
          f"({min(net_t):.3f}–{max(net_t):.3f})")
    print(f"ratio network / in-process: {med(ratios):.2f}x (per round {min(ratios):.2f}–"
          f"{max(ratios):.2f})")
    print(f"same samples every round: {all(same)}")
    print(f"policy artifact (rivc-snn, {cfg.env} {cfg.hidden}): {size / 1024:.1f} KiB")
    print(f"sample upload over loopback: {med(uploads) / 1024:.1f} KiB/s of collection")


def one_round(cfg, common, n_edges):
    with tempfile.TemporaryDirectory() as tmp:
        local, net = Path(tmp) / "local", Path(tmp) / "net"
        assert rivc("train", *common, "--out", local).wait() == 0
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        serve = rivc("serve", *common, "--edges", n_edges, "--out", net,
                     "--bind", f"tcp://127.0.0.1:{port}")
        edges = [rivc("edge", "--connect", f"tcp://127.0.0.1:{port}", "--horizon",
                      cfg.horizon, "--edge-id", f"e{i}", "--give-up", "10")
                 for i in range(n_edges)]
        assert serve.wait() == 0
        for e in edges:
            e.wait()
        return read_metrics(local), read_metrics(net)


if __name__ == "__main__":
    main()
