"""How exactly the Akida engine runs a trained θq, layer by layer (docs/deploy.md, "Measured").

For each run directory (trained with ``--profile akd1000``), on the states of a few episodes of
its SNN policy: the share of identical activation levels of every layer between θq (the QNN's
integer levels, rivc's model of the engine) and the Akida engine's software output; the
argmax agreement of the engine with θq; and the argmax agreement of rivc's IF-neuron SNN
simulation (the run's ``snn_policy.safetensors``, ``akd1000`` profile) with the engine.

    python scripts/akida_exactness.py RUN [RUN ...] [--episodes 3]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from rivc.deploy.commands import load_run_parts
from rivc.deploy.report import policy_states
from rivc.learn.akida import engine_outputs, qnn_levels, to_policy
from rivc.learn.convert import qnn_argmax


def measure(run: Path, episodes: int) -> None:
    parts = load_run_parts(run)
    obs = policy_states(parts.cfg, parts.snn, episodes)
    policy = to_policy(parts.qnet, parts.obs_shape)
    levels = qnn_levels(parts.qnet, obs)
    shift = 1 if policy.encoding == "levels" else 0  # InputData is the engine's layer 0
    same = []
    for i, want in enumerate(levels[:-1]):
        got = engine_outputs(policy, obs, upto=i + shift)
        want = want.permute(0, 2, 3, 1) if want.dim() == 4 else want
        same.append(float((got.reshape(want.shape) == want.numpy()).mean()))
    sums = policy.sums(obs)
    out_same = float((sums == levels[-1]).to(torch.float64).mean())
    engine_arg = policy(obs).argmax(-1)
    print(f"{run}: {parts.cfg.env}, {len(obs)} states of the SNN policy")
    print("  identical levels per hidden layer (θq vs engine): "
          + ", ".join(f"{s:.4f}" for s in same) + f"; output sums {out_same:.4f}")
    print(f"  argmax agreement engine vs θq: "
          f"{float((engine_arg == qnn_argmax(parts.qnet, obs)).float().mean()):.4f}")
    print(f"  argmax agreement rivc's IF SNN ({parts.snn.neuron}, T = {parts.snn.timesteps}) "
          f"vs engine: {float((parts.snn(obs).argmax(-1) == engine_arg).float().mean()):.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()
    torch.set_num_threads(1)
    np.set_printoptions(precision=4)
    for run in args.runs:
        measure(run, args.episodes)


if __name__ == "__main__":
    main()
