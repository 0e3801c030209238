"""A grid of runs: every (task, method, variant, seed) an ordinary run directory, run in
parallel processes or on a Ray cluster, reused when finished and resumed when not.

Run directories are named from what makes them differ, so experiments share them: the bit
sweep's 4-bit RIVC on ``cartpole-quick`` *is* the method comparison's RIVC run::

    OUT/<preset>/<method>[__<variant>]/seed<N>/      (config.json, metrics.jsonl, ...)

``run_grid`` shows the whole grid's progress (runs done / running / left, the time left
estimated from the runs finished so far) and returns when every run has all its iterations.
Each run is single-threaded (``torch.set_num_threads(1)``) so that N workers use N cores.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from rivc.learn.config import TrainConfig, preset


@dataclass(frozen=True)
class RunSpec:
    """One run of a grid: a preset, the overrides that make it this run, its folder."""

    preset: str
    method: str
    seed: int
    variant: str = ""
    """A short name for the overrides beyond method and seed (``k8-chip8``), '' for none."""
    overrides: dict = field(default_factory=dict, hash=False, compare=False)

    @property
    def name(self) -> str:
        method = self.method + (f"__{self.variant}" if self.variant else "")
        return f"{self.preset}/{method}/seed{self.seed}"

    @property
    def group(self) -> str:
        """What the seeds of one curve share: ``preset/method[__variant]``."""
        return self.name.rsplit("/", 1)[0]

    def config(self) -> TrainConfig:
        return preset(self.preset, method=self.method, seed=self.seed, **self.overrides)


IGNORED_KEYS = ("iterations", "device", "threads", "compile")
"""Config keys a reused run may differ in from its spec (the grid sets the iterations; device,
threads and compile change how fast a run goes, not what it computes)."""


def progress_of(spec: RunSpec, out: Path) -> int:
    """Iterations completed in ``spec``'s run directory — with their metrics *and* their
    checkpoint (a run killed between the two is not done) — 0 when absent. A run directory
    whose config is not the spec's is refused (``ValueError`` naming the keys)."""
    from rivc.learn.config import resolve
    from rivc.learn.run import (
        CONFIG,
        checkpoint_iteration,
        latest_checkpoint,
        load_config,
        read_metrics,
    )

    run_dir = Path(out) / spec.name
    if not (run_dir / CONFIG).exists():
        return 0
    have, want = load_config(run_dir).to_dict(), resolve(spec.config()).to_dict()
    differ = sorted(k for k in want if k not in IGNORED_KEYS and have.get(k) != want[k])
    if differ:
        raise ValueError(f"{run_dir} holds another run than the grid's ({', '.join(differ)} "
                         "differ); move it away or use another --out")
    ckpt = latest_checkpoint(run_dir)
    done = checkpoint_iteration(ckpt) + 1 if ckpt is not None else 0
    return min(len(read_metrics(run_dir)), done)


def is_done(spec: RunSpec, out: Path) -> bool:
    return progress_of(spec, out) >= spec.config().iterations


def run_one(spec: RunSpec, out: str, threads: int = 1) -> dict:
    """Train or resume one run (in a worker process); returns its name and wall time."""
    import torch

    from rivc.learn.fused import ELEMENTWISE_ENV
    from rivc.learn.run import CONFIG, read_metrics, resume, train

    torch.set_num_threads(threads)
    with _environ(ELEMENTWISE_ENV, str(threads)):  # the update's tanh too: N workers, N cores
        run_dir = Path(out) / spec.name
        t0 = time.perf_counter()
        if (run_dir / CONFIG).exists():  # an interrupted run: on to the grid's iterations
            resume(run_dir, iterations=spec.config().iterations, progress=lambda s: None)
        else:
            train(spec.config(), run_dir, progress=lambda s: None)
        rows = read_metrics(run_dir)
    return {"name": spec.name, "seconds": time.perf_counter() - t0,
            "final": rows[-1]["reward_mean"] if rows else None}


@contextlib.contextmanager
def _environ(name: str, value: str):
    """``os.environ[name] = value`` for the block (a one-worker grid runs in the caller's
    process, which keeps its own setting afterwards)."""
    was = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if was is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = was


class _Progress:
    def __init__(self, total: int, done: int, workers: int, log: Callable[[str], None]):
        self.total, self.done, self.workers, self.log = total, done, workers, log
        self.seconds: list[float] = []
        self.t0 = time.monotonic()

    def finished(self, result: dict, running: int) -> None:
        self.done += 1
        self.seconds.append(result["seconds"])
        left = self.total - self.done
        eta = ""
        if left and self.seconds:
            per = sum(self.seconds) / len(self.seconds)
            eta = f", ~{_duration(per * left / max(1, self.workers))} left"
        final = "" if result["final"] is None else f" final reward {result['final']:.1f}"
        self.log(f"[{self.done}/{self.total}] {result['name']}:{final} "
                 f"({_duration(result['seconds'])}) — running {running}, left "
                 f"{left - running}{eta}")


def _duration(s: float) -> str:
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.1f} min"


def run_grid(specs: list[RunSpec], out: Path, *, workers: int | None = None,
             ray_address: str | None = None, progress: Callable[[str], None] = print) -> None:
    """Run every spec not finished yet into ``out``: in ``workers`` processes (default: the
    number of cores), or as Ray tasks on the cluster at ``ray_address``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if len({s.name for s in specs}) != len(specs):
        raise ValueError("two runs of the grid have the same name")
    for s in specs:
        s.config()  # every config is valid before anything starts
    todo = [s for s in specs if not is_done(s, out)]
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    progress(f"grid of {len(specs)} runs in {out}: {len(specs) - len(todo)} done already, "
             f"{len(todo)} to run on {'Ray at ' + ray_address if ray_address else ''}"
             f"{'' if ray_address else f'{workers} worker(s)'}")
    if not todo:
        return
    bar = _Progress(len(specs), len(specs) - len(todo), workers, progress)
    if ray_address:
        from rivc.experiments.ray_backend import run_on_ray

        run_on_ray(todo, out, ray_address, bar)
        return
    if workers == 1:
        failed = []
        for s in todo:
            try:
                bar.finished(run_one(s, str(out)), running=0)
            except Exception as e:  # one broken run must not stop the others
                failed.append(s.name)
                bar.log(f"FAILED {s.name}: {type(e).__name__}: {e}")
        _raise_failed(failed)
        return
    _run_pool(todo, out, workers, bar)


def _run_pool(todo: list[RunSpec], out: Path, workers: int, bar: _Progress) -> None:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # torch and fork do not mix
    failed = []
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        names = {pool.submit(run_one, s, str(out)): s.name for s in todo}
        pending: set[Future] = set(names)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                try:
                    bar.finished(f.result(), running=min(len(pending), workers))
                except Exception as e:  # one broken run must not stop the others
                    failed.append(names[f])
                    bar.log(f"FAILED {names[f]}: {type(e).__name__}: {e}")
    _raise_failed(failed)


def _raise_failed(failed: list[str]) -> None:
    if failed:
        raise RuntimeError(f"{len(failed)} run(s) failed: {', '.join(failed)}; run the "
                           "command again to resume them")
