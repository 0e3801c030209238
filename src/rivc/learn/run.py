"""Run directories: training with progress, checkpoints, resume, figures.

A run directory holds::

    config.json                 the resolved TrainConfig (the values that ran)
    metrics.jsonl               one JSON object per completed iteration
    learning_curve.png          SNN reward (mean ± std) and agreement rate per iteration
    snn_policy.safetensors      the latest SNN policy θs = convert(Q(θf)) (rivc-snn format)
    <chip artifact>             with a chip's --runtime: the latest model of θq on the chip
                                (its backend names the file: akida_policy.safetensors)
    checkpoints/iter_NNNN/      θf, Adam state, replay D and state.json after iteration NNNN
    tb/                         the metrics as TensorBoard scalars (with the tensorboard extra)

Every file is written atomically; a checkpoint folder is built under a temporary name and
renamed into place, so an interrupted run resumes from its last complete iteration. Resume
checks the newest checkpoint before it touches anything and falls back to the older one kept
on disk when the newest is damaged (and says so).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch

from rivc.io import atomic_write_json, atomic_write_text, read_bounded_text, read_json
from rivc.learn.backends import get_chip
from rivc.learn.buffer import ReplayBuffer
from rivc.learn.config import TrainConfig, resolve
from rivc.learn.learners import Learner, check_buildable, make_learner
from rivc.learn.loop import ProgressFn, format_row, run_iteration
from rivc.runtime import kernels
from rivc.runtime.collector import LocalCollector

CONFIG, METRICS, CURVE, POLICY, CKPTS = (
    "config.json", "metrics.jsonl", "learning_curve.png", "snn_policy.safetensors", "checkpoints")
KEEP_CHECKPOINTS = 2
METRIC_NUMBERS = ("reward_mean", "reward_std", "reward_min", "reward_max", "agreement", "loss",
                  "samples")
"""Keys of a metrics row that hold a number (or null) when present."""


TB_SCALARS = {"reward/mean": "reward_mean", "reward/std": "reward_std",
              "agreement/rate": "agreement", "train/loss": "loss", "train/samples": "samples",
              "train/buffer_size": "buffer_size", "time/collect_s": "collect_s",
              "time/update_s": "update_s", "time/convert_s": "convert_s",
              "time/grad_steps_per_s": "grad_steps_per_s",
              "neurobench/activation_sparsity": "nb_activation_sparsity",
              "neurobench/effective_acs": "nb_effective_acs",
              "neurobench/effective_macs": "nb_effective_macs",
              "neurobench/membrane_updates": "nb_membrane_updates",
              "neurobench/footprint": "nb_footprint",
              "neurobench/connection_sparsity": "nb_connection_sparsity"}
"""TensorBoard tag → metrics key; tags are grouped so that a grid of runs compares in one view
(``tensorboard --logdir GRID``)."""


class TensorBoard:
    """Each iteration's metrics as TensorBoard scalars in ``RUN/tb`` when ``tensorboardX`` (the
    ``tensorboard`` extra) is installed; nothing otherwise."""

    def __init__(self, run_dir: Path) -> None:
        self.writer = None
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            return
        try:
            self.writer = SummaryWriter(str(Path(run_dir) / "tb"))
        except Exception as e:  # a broken tensorboardX must not stop a run
            print(f"TensorBoard scalars off: {type(e).__name__}: {e}")

    def write(self, row: dict) -> None:
        if self.writer is None:
            return
        step = row["iteration"] + 1
        for tag, key in TB_SCALARS.items():
            if row.get(key) is not None:
                self.writer.add_scalar(tag, float(row[key]), step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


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


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be restored (the message names the file)."""


def save_checkpoint(run_dir: Path, learner: Learner, iteration: int) -> Path:
    ckpts = run_dir / CKPTS
    ckpts.mkdir(exist_ok=True)
    final = ckpts / f"iter_{iteration:04d}"
    tmp = ckpts / f".iter_{iteration:04d}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    learner.save_state(tmp)
    learner.buffer.save(tmp / "buffer.npz")
    atomic_write_json(tmp / "state.json", {"iteration": iteration})
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    for old in sorted(ckpts.glob("iter_*"))[:-KEEP_CHECKPOINTS]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def checkpoints(run_dir: Path) -> list[Path]:
    """Complete checkpoint folders, newest first."""
    done = [p for p in (Path(run_dir) / CKPTS).glob("iter_*") if (p / "state.json").exists()]
    return sorted(done, reverse=True)


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = checkpoints(run_dir)
    return found[0] if found else None


def checkpoint_iteration(ckpt: Path) -> int:
    """The iteration a checkpoint completed, checked against its folder name."""
    try:
        it = read_json(ckpt / "state.json", "config")["iteration"]
    except (ValueError, KeyError, TypeError) as e:
        raise CheckpointError(f"{ckpt / 'state.json'}: unreadable ({type(e).__name__})") from None
    if isinstance(it, bool) or not isinstance(it, int) or it < 0 or \
            ckpt.name != f"iter_{it:04d}":
        raise CheckpointError(f"{ckpt / 'state.json'}: iteration {it!r} does not match the "
                              f"folder {ckpt.name}")
    return it


def load_checkpoint(learner: Learner, ckpt: Path) -> int:
    """Restore the learner's state and D from ``ckpt``; returns the iteration it completed.
    :class:`CheckpointError` naming the damaged file (the learner's weights may then be half
    loaded: :func:`restore` loads an older checkpoint over them, or stops the run)."""
    iteration = checkpoint_iteration(ckpt)
    try:
        buffer = ReplayBuffer.load(ckpt / "buffer.npz")
    except Exception as e:  # numpy raises several types on damaged archives
        raise CheckpointError(f"{ckpt / 'buffer.npz'}: {type(e).__name__}: "
                              f"{str(e).splitlines()[0][:200] if str(e) else ''}") from None
    if buffer.obs_shape != learner.buffer.obs_shape or buffer.capacity != learner.buffer.capacity:
        raise CheckpointError(f"{ckpt / 'buffer.npz'}: replay of shape {buffer.obs_shape} and "
                              f"capacity {buffer.capacity} does not fit this run's")
    try:
        buffer.check(n_actions=learner.spaces.n_actions)
    except ValueError as e:
        raise CheckpointError(f"{ckpt / 'buffer.npz'}: {e}") from None
    try:
        learner.load_state(ckpt)
    except Exception as e:  # safetensors / torch raise several types on damaged files
        raise CheckpointError(f"{ckpt}: weights or optimizer state damaged ({type(e).__name__}: "
                              f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None
    learner.buffer = buffer
    return iteration


def restore(learner: Learner, run_dir: Path, progress: ProgressFn) -> int:
    """Load the newest checkpoint that is intact (saying so when it skips one); returns the
    next iteration to run (0 when there is none)."""
    errors = []
    for ckpt in checkpoints(run_dir):
        try:
            done = load_checkpoint(learner, ckpt)
        except CheckpointError as e:
            errors.append(str(e))
            progress(f"checkpoint {ckpt.name} is damaged, trying an older one: {e}")
            continue
        return done + 1
    if errors:
        raise CheckpointError(f"no intact checkpoint in {run_dir / CKPTS}: " + "; ".join(errors))
    return 0


# ---------------------------------------------------------------------------- metrics


def read_metrics(run_dir: Path) -> list[dict]:
    """The rows of ``metrics.jsonl``; a torn last line (a run killed while appending) is
    skipped, any other unreadable line is an error naming the file and line."""
    path = Path(run_dir) / METRICS
    if not path.exists():
        return []
    lines = read_bounded_text(path, "metrics").splitlines()
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if n == len(lines):
                continue  # torn by an interrupted append; rewritten on resume
            raise ValueError(f"{path}: line {n} is not a JSON object") from None
        _check_row(row, path, n, previous=rows[-1]["iteration"] if rows else -1)
        rows.append(row)
    return rows


def _check_row(row, path: Path, n: int, *, previous: int) -> None:
    """A metrics row: an object whose ``iteration`` is the next integer after ``previous``
    and whose numbers (``reward_mean``, ...) are numbers or null."""
    if not isinstance(row, dict):
        raise ValueError(f"{path}: line {n} is not a metrics row (a JSON object)")
    it = row.get("iteration")
    if isinstance(it, bool) or not isinstance(it, int) or it != previous + 1:
        raise ValueError(f"{path}: line {n}: iteration {it!r} must be the integer "
                         f"{previous + 1} (rows count up from 0)")
    for key in METRIC_NUMBERS:
        v = row.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise ValueError(f"{path}: line {n}: {key} = {v!r} must be a number or null")


def plot_learning_curve(rows: list[dict], path: Path, title: str = "") -> None:
    """Reward mean ± std of the SNN policy and the agreement rate, per iteration. The band is
    clipped to the iteration's worst and best episode (rows with ``reward_min`` and
    ``reward_max``), so it never shows rewards no episode had (above CartPole's T, say)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    it = [r["iteration"] + 1 for r in rows]
    mean = np.asarray([r["reward_mean"] for r in rows], float)
    std = np.asarray([r["reward_std"] for r in rows], float)
    lo = np.asarray([r.get("reward_min", -np.inf) for r in rows], float)
    hi = np.asarray([r.get("reward_max", np.inf) for r in rows], float)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(6, 5), sharex=True,
                                   gridspec_kw={"height_ratios": [2, 1]})
    ax1.plot(it, mean, marker="o", ms=3, label="SNN policy (mean ± std of the episodes)")
    ax1.fill_between(it, np.maximum(mean - std, lo), np.minimum(mean + std, hi), alpha=0.25)
    ax1.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax1.set_ylabel("total reward per episode")
    ax1.set_title(title)
    ax1.grid(alpha=0.3)
    ax1.legend(loc="best", fontsize=8)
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


def train(cfg: TrainConfig, run_dir: Path, *, progress: ProgressFn = print,
          collector=None) -> Path:
    """A new run of ``cfg`` in ``run_dir`` (created; must not already hold a run).

    ``collector`` (default: in-process :class:`LocalCollector`) is where samples come from,
    e.g. a :class:`rivc.learn.server.NetworkCollector`; the learner does not know which.
    """
    cfg = resolve(cfg)
    collector = collector or _collector_for(cfg)  # a bad env or env option fails here,
    try:                                             # before anything is written
        check_buildable(cfg, collector.spaces())
        check_extras(cfg)  # before the run directory exists
        run_dir = prepare_run_dir(run_dir)
    except BaseException:
        collector.close()
        raise
    atomic_write_json(run_dir / CONFIG, cfg.to_dict())
    return _loop(cfg, run_dir, start=0, progress=progress, collector=collector)


def check_extras(cfg: TrainConfig) -> None:
    """Raise :class:`rivc.extras.MissingExtra` when the run needs an extra that is not
    installed (``--neurobench``: the neurobench extra), before anything is collected."""
    if cfg.neurobench:
        from rivc.learn.neurobench import check_available

        check_available()


def load_config(run_dir: Path) -> TrainConfig:
    """The resolved config of the run in ``run_dir``."""
    run_dir = Path(run_dir)
    path = run_dir / CONFIG
    if not path.exists():
        raise ValueError(f"{run_dir} holds no run (no {CONFIG}) to resume")
    d = read_json(path, "config")
    try:
        return resolve(TrainConfig.from_dict(d))
    except (TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"{path}: {e}") from None


def describe(cfg: TrainConfig) -> str:
    """The run header: preset, method, iterations, bits, neuron, and where the SNN runs (the
    chip profile whose grids θq is trained on, and the runtime that collects the samples)."""
    chip = get_chip(cfg.runtime)
    engine = f"the {cfg.runtime} engine" if chip is not None else "rivc's simulator"
    where = f"samples collected by {engine} (runtime {cfg.runtime})"
    return (f"{cfg.preset} preset, {cfg.method}, {cfg.iterations} iterations, {cfg.bits}-bit, "
            f"{cfg.neuron} neurons, profile {cfg.profile}, {where}")


def resume(run_dir: Path, *, iterations: int | None = None, progress: ProgressFn = print,
           collector=None) -> Path:
    """Continue the run in ``run_dir`` from its last complete iteration (to ``iterations``)."""
    run_dir = Path(run_dir)
    cfg = load_config(run_dir)
    read_metrics(run_dir)  # a damaged metrics file stops here, before anything is written
    if iterations is not None and iterations != cfg.iterations:
        cfg = cfg.replace(iterations=iterations)
        atomic_write_json(run_dir / CONFIG, cfg.to_dict())
    return _loop(cfg, run_dir, start=None, progress=progress, collector=collector)


def _loop(cfg: TrainConfig, run_dir: Path, *, start: int | None, progress: ProgressFn,
          collector) -> Path:
    check_extras(cfg)  # a resumed run too, before it collects
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    collector = collector or _collector_for(cfg)
    board = TensorBoard(run_dir)
    simulation_setting = kernels.get_compile()
    kernels.set_compile(cfg.compile)  # the in-process SNN simulation, for this run
    try:
        learner = make_learner(cfg, spaces=collector.spaces())
        rows = read_metrics(run_dir)
        if start is None:
            start = restore(learner, run_dir, progress)
            rows = [r for r in rows if r["iteration"] < start]
            atomic_write_text(run_dir / METRICS, "".join(json.dumps(r) + "\n" for r in rows))
            progress(f"resuming {run_dir} at iteration {start + 1}/{cfg.iterations}: "
                     f"{describe(cfg)}")
        else:
            progress(f"run {run_dir}: {describe(cfg)}")
        learner.prepare(progress)  # the update step's compile, beside the first iterations
        for i in range(start, cfg.iterations):
            row = run_iteration(learner, collector, i)
            rows.append(row)
            with open(run_dir / METRICS, "a") as f:
                f.write(json.dumps(row) + "\n")
            board.write(row)
            learner.snn().save(run_dir / POLICY)
            on_chip = learner.chip_policy()
            if on_chip is not None:
                on_chip.save(run_dir / get_chip(cfg.runtime).artifact_file)
            save_checkpoint(run_dir, learner, i)
            plot_learning_curve(rows, run_dir / CURVE, title=f"{cfg.env} — {cfg.method}")
            progress(format_row(row, cfg.iterations))
        finish = getattr(collector, "finish", None)  # networked: tell the edges, who stop
        if finish is not None:
            finish()
    finally:
        kernels.set_compile(simulation_setting)
        collector.close()
        board.close()
    return run_dir
