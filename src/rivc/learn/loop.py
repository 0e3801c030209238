"""Algorithm 1 of the paper (docs/method.md §5), over any learner and any collector.

The learner (server) and the edge side meet only through a
:class:`~rivc.runtime.collector.Collector`: a policy artifact goes down, a rollout of
transitions comes up. One iteration i::

    θq = Q(θf);  θs = convert(θq)                    publish θs as policy version i
    D ← D ∪ E episodes of softmax(β·P_s) by the edge  (FIFO of capacity U)
    θ⁻ = θf;  y = CVI targets for all of D            once: θ⁻ is fixed for the iteration
    C epochs: shuffle D, minibatches of B, loss ½(y − P(s,a; Q_noisy(θf)))², Adam step on θf
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from rivc.learn.learners import Learner
from rivc.runtime.collector import Collector

ProgressFn = Callable[[str], None]


def run_iteration(learner: Learner, collector: Collector, iteration: int) -> dict:
    """One pass of Algorithm 1; returns the iteration's metrics row (docs/method.md §5 log)."""
    cfg = learner.cfg
    t0 = time.perf_counter()
    artifact = learner.policy(iteration)
    t1 = time.perf_counter()
    rollout = collector.collect(artifact, n_episodes=cfg.episodes)
    t2 = time.perf_counter()
    learner.buffer.add(rollout.transitions)
    agreement = learner.agreement(rollout.transitions.obs)
    t3 = time.perf_counter()
    # NeuroBench's metrics of the policy that collected these states, before the update
    field = field_metrics(learner, rollout.transitions.obs, iteration)
    compiling = _compiling(learner)
    t_update = time.perf_counter()
    update = learner.update(iteration)
    t4 = time.perf_counter()
    compiling = compiling or _compiling(learner)
    returns = np.asarray(rollout.episode_returns, dtype=np.float64)
    return collector.iteration_stats() | field | {
        "iteration": iteration,
        "policy_version": artifact.version,
        "reward_mean": float(returns.mean()),
        "reward_std": float(returns.std()),
        "reward_min": float(returns.min()),
        "reward_max": float(returns.max()),
        "episodes": len(returns),
        "samples": len(rollout.transitions),
        "buffer_size": len(learner.buffer),
        "agreement": agreement,
        "loss": update.loss,
        "grad_steps": update.steps,
        "convert_s": t1 - t0,
        "collect_s": t2 - t1,
        "agreement_s": t3 - t2,
        "update_s": t4 - t_update,
        "grad_steps_per_s": update.steps / max(t4 - t_update, 1e-9),
        "compiling": compiling,
    }


def _compiling(learner: Learner) -> bool:
    """Whether the learner's update step compiles beside this iteration (its steps/s is then
    not the compiled step's)."""
    is_compiling = getattr(learner, "compiling", None)
    return bool(is_compiling and is_compiling())


def field_metrics(learner: Learner, states: np.ndarray, iteration: int) -> dict:
    """NeuroBench's metrics of the policy that collected ``states`` (call it before the
    update), every
    ``cfg.neurobench`` iterations and at the last (:func:`rivc.learn.neurobench.iteration_metrics`,
    with the seconds they took as ``neurobench_s``); nothing when that setting is 0."""
    cfg = learner.cfg
    every = cfg.neurobench
    if not every or (iteration % every and iteration != cfg.iterations - 1):
        return {}
    from rivc.learn.neurobench import ITERATION_KEYS, iteration_metrics

    t0 = time.perf_counter()
    try:
        row = iteration_metrics(learner.snn(), states)
    except Exception as err:  # a failed measurement is the row's, not the run's end
        row = dict.fromkeys(ITERATION_KEYS.values()) | {
            "nb_error": f"{type(err).__name__}: {err}"[:500]}
    return row | {"neurobench_s": time.perf_counter() - t0}


def format_row(row: dict, total: int) -> str:
    agree = "  n/a" if row["agreement"] is None else f"{row['agreement']:.3f}"
    loss = "     n/a" if row["loss"] is None else f"{row['loss']:8.4f}"
    return (
        f"iter {row['iteration'] + 1:>3}/{total}  "
        f"reward {row['reward_mean']:6.1f} ± {row['reward_std']:5.1f}  "
        f"agree {agree}  loss {loss}  "
        f"collect {row['collect_s']:5.2f}s  convert {row['convert_s']:5.3f}s  "
        f"update {row['update_s']:5.2f}s ({row['grad_steps_per_s']:.0f} steps/s"
        + (", while the update step compiled)" if row.get("compiling") else ")")
        + _field_text(row)
    )


def _field_text(row: dict) -> str:
    """The NeuroBench columns of a row that has them (``--neurobench``), else nothing."""
    if row.get("nb_error"):
        return f"  neurobench failed: {row['nb_error']}"
    if row.get("nb_activation_sparsity") is None:
        return ""
    return (f"  neurobench: sparsity {row['nb_activation_sparsity']:.3f}, "
            f"{row['nb_effective_acs']:.0f} ACs, {row['nb_effective_macs']:.0f} MACs")
