"""Run directories: training with progress, checkpoints, resume, figures (DESIGN rule 10).

A run directory holds::

    config.json                 the resolved TrainConfig
    metrics.jsonl               one JSON object per completed iteration
    learning_curve.png          SNN reward (mean ± std) and agreement rate per iteration
    snn_policy.safetensors      the latest SNN policy θs = convert(Q(θf)) (rivc-snn format)
    checkpoints/iter_NNNN/      θf, Adam state, replay D and state.json after iteration NNNN

Every file is written atomically; a checkpoint folder is built under a temporary name and
renamed into place, so an interrupted run resumes from its last complete iteration.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from rivc.config import TrainConfig
from rivc.data.buffer import ReplayBuffer
from rivc.io import atomic_write_json, atomic_write_text
from rivc.loop import (
    Learner,
    LocalCollector,
    ProgressFn,
    RSTDPLearner,
    format_row,
    make_learner,
    run_iteration,
)

CONFIG, METRICS, CURVE, POLICY, CKPTS = (
    "config.json", "metrics.jsonl", "learning_curve.png", "snn_policy.safetensors", "checkpoints")
KEEP_CHECKPOINTS = 2


def default_run_dir(cfg: TrainConfig, root: str | Path = "runs") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    env = cfg.env.replace("/", "-")
    return Path(root) / f"{env}__{cfg.method}__{cfg.seed}__{stamp}"


def prepare_run_dir(path: Path) -> Path:
    """Create ``path`` for a new run; refuse a folder that already holds a run or is unwritable."""
    path = Path(path)
    if (path / CONFIG).exists():
        raise ValueError(
            f"{path} already holds a run; continue it with `rivc train --resume {path}`")
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"output directory {str(path)!r} is not writable: {e.strerror}") from None
    return path


# ---------------------------------------------------------------------------- checkpoints


def _optimizer_to_safetensors(opt: torch.optim.Optimizer, path: Path) -> None:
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
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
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


def save_checkpoint(run_dir: Path, learner: Learner | RSTDPLearner, iteration: int) -> Path:
    ckpts = run_dir / CKPTS
    ckpts.mkdir(exist_ok=True)
    final = ckpts / f"iter_{iteration:04d}"
    tmp = ckpts / f".iter_{iteration:04d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    save_file(learner.state_tensors(), str(tmp / "theta_f.safetensors"),
              metadata={"method": learner.cfg.method})
    if learner.opt is not None:
        _optimizer_to_safetensors(learner.opt, tmp / "optimizer.safetensors")
    learner.buffer.save(tmp / "buffer.npz")
    atomic_write_json(tmp / "state.json", {"iteration": iteration})
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    for old in sorted(ckpts.glob("iter_*"))[:-KEEP_CHECKPOINTS]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def latest_checkpoint(run_dir: Path) -> Path | None:
    done = sorted(p for p in (Path(run_dir) / CKPTS).glob("iter_*") if (p / "state.json").exists())
    return done[-1] if done else None


def load_checkpoint(learner: Learner | RSTDPLearner, ckpt: Path) -> int:
    """Restore θf, Adam and D from ``ckpt``; returns the iteration it completed."""
    learner.load_state_tensors(load_file(str(ckpt / "theta_f.safetensors")))
    if learner.opt is not None:
        _optimizer_from_safetensors(learner.opt, ckpt / "optimizer.safetensors")
    learner.buffer = ReplayBuffer.load(ckpt / "buffer.npz")
    return int(json.loads((ckpt / "state.json").read_text())["iteration"])


# ---------------------------------------------------------------------------- metrics


def read_metrics(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / METRICS
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def plot_learning_curve(rows: list[dict], path: Path, title: str = "") -> None:
    """Reward mean ± std of the SNN policy and the agreement rate, per iteration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] + 1 for r in rows]
    mean = [r["reward_mean"] for r in rows]
    std = [r["reward_std"] for r in rows]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6, 5), sharex=True,
                                   gridspec_kw={"height_ratios": [2, 1]})
    ax1.plot(it, mean, marker="o", ms=3, label="SNN policy")
    ax1.fill_between(it, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                     alpha=0.25)
    ax1.set_ylabel("total reward per episode")
    ax1.set_title(title)
    ax1.grid(alpha=0.3)
    ax1.legend(loc="lower right")
    agree = [float("nan") if r["agreement"] is None else r["agreement"] for r in rows]
    ax2.plot(it, agree, color="tab:green", marker="o", ms=3)
    ax2.set_ylim(0, 1.02)
    ax2.set_ylabel("agreement rate")
    ax2.set_xlabel("iteration")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------- training


def _collector_for(cfg: TrainConfig) -> LocalCollector:
    return LocalCollector(env_id=cfg.env, horizon=cfg.horizon, n_envs=cfg.lockstep_envs,
                          env_options=cfg.env_options)


def _learner_for(cfg: TrainConfig, collector) -> Learner | RSTDPLearner:
    obs_shape, n_actions, obs_dtype = collector.spaces()
    return make_learner(cfg, obs_shape=obs_shape, n_actions=n_actions, obs_dtype=obs_dtype)


def train(cfg: TrainConfig, run_dir: Path, *, progress: ProgressFn = print,
          collector=None) -> Path:
    """A new run of ``cfg`` in ``run_dir`` (created; must not already hold a run).

    ``collector`` (default: in-process :class:`LocalCollector`) is where samples come from,
    e.g. a :class:`rivc.edge.learner.NetworkCollector`; the learner does not know which.
    """
    collector = collector or _collector_for(cfg)  # a bad env or env option fails here,
    try:                                             # before anything is written
        run_dir = prepare_run_dir(run_dir)
    except BaseException:
        collector.close()
        raise
    atomic_write_json(run_dir / CONFIG, cfg.to_dict())
    return _loop(cfg, run_dir, start=0, progress=progress, collector=collector)


def load_config(run_dir: Path) -> TrainConfig:
    run_dir = Path(run_dir)
    if not (run_dir / CONFIG).exists():
        raise ValueError(f"{run_dir} holds no run (no {CONFIG}) to resume")
    return TrainConfig.from_dict(json.loads((run_dir / CONFIG).read_text()))


def resume(run_dir: Path, *, iterations: int | None = None, progress: ProgressFn = print,
           collector=None) -> Path:
    """Continue the run in ``run_dir`` from its last complete iteration (to ``iterations``)."""
    run_dir = Path(run_dir)
    cfg = load_config(run_dir)
    if iterations is not None and iterations != cfg.iterations:
        cfg = cfg.replace(iterations=iterations)
        atomic_write_json(run_dir / CONFIG, cfg.to_dict())
    return _loop(cfg, run_dir, start=None, progress=progress, collector=collector)


def _loop(cfg: TrainConfig, run_dir: Path, *, start: int | None, progress: ProgressFn,
          collector) -> Path:
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    collector = collector or _collector_for(cfg)
    learner = _learner_for(cfg, collector)
    rows = read_metrics(run_dir)
    if start is None:
        ckpt = latest_checkpoint(run_dir)
        start = 0 if ckpt is None else load_checkpoint(learner, ckpt) + 1
        rows = [r for r in rows if r["iteration"] < start]
        atomic_write_text(run_dir / METRICS, "".join(json.dumps(r) + "\n" for r in rows))
        progress(f"resuming {run_dir} at iteration {start + 1}/{cfg.iterations}")
    else:
        progress(f"run {run_dir}: {cfg.preset} preset, {cfg.iterations} iterations, "
                 f"{cfg.bits}-bit, {cfg.neuron} neurons")
    try:
        for i in range(start, cfg.iterations):
            row = run_iteration(learner, collector, i)
            rows.append(row)
            with open(run_dir / METRICS, "a") as f:
                f.write(json.dumps(row) + "\n")
            learner.snn().save(run_dir / POLICY)
            save_checkpoint(run_dir, learner, i)
            plot_learning_curve(rows, run_dir / CURVE, title=f"{cfg.env} — {cfg.method}")
            progress(format_row(row, cfg.iterations))
    finally:
        collector.close()
    return run_dir
