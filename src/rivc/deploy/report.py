"""``rivc deploy report RUN``: latency, operations and energy per action of every target, in one
run, beside the paper's Table 3 (docs/deploy.md).

Targets, each timed at batch 1 on this machine (median of ``repeats`` calls, one torch thread):

- the FPNN on the CPU — θq's dense float forward, in torch and in onnxruntime (its ONNX export);
- rivc's SNN simulator (the run's ``snn_policy.safetensors``);
- the Akida engine in software (the Akida model of θq, :mod:`rivc.learn.akida`), and the board
  with its power meter when ``akida.devices()`` lists one.

Operations per action, averaged over the states of a few episodes of the SNN policy:

- FPNN: multiply-accumulates, ``Σ_l outputs_l × fan-in_l``;
- SNN: layer 1's MACs once (its input is the analog observation, a constant current) plus the
  synaptic operations of the spiking layers, ``Σ_l Σ_t spikes_{l−1}(t) × fan-out`` (accumulates),
  counted from the simulation's spike counts (borders of convolutions included);
- Akida: the input layer's MACs plus one accumulate per non-zero activation event and
  outgoing synapse, from θq's activation levels (Akida layers pass multi-bit events once).

Energy per action is ``ops × energy per op`` from :data:`ENERGY_PJ` (arithmetic only — memory
traffic, which dominates on real hardware, is not in it): an estimate to compare the targets'
arithmetic, not a measurement. The board's power meter, when present, is.

NeuroBench's metrics of the SNN on the same states (:mod:`rivc.learn.neurobench`, computed by
the ``neurobench`` package when the extra is installed), each beside rivc's own count with a
note on where the definitions differ, and the closed-loop score of its CartPole example
(mean, standard deviation and risk of the returns of ``score_episodes`` episodes).
"""

from __future__ import annotations

import json
import platform
from pathlib import Path

import torch
from torch import Tensor

from rivc.io import atomic_write_text
from rivc.learn.backends import chip_backends
from rivc.learn.costs import (
    ENERGY_PJ,
    ENERGY_SOURCE,
    macs,
    median_latency,
    report_row,
    snn_ops,
)
from rivc.runtime.snn import SNN

PAPER_TABLE3 = {
    "fpnn": {"device": "Raspberry Pi 4 (FPNN)", "latency_ms": 205.0, "power_mw": 61.0},
    "snn": {"device": "Akida AKD1000 (SNN)", "latency_ms": 40.0, "power_mw": 4.0},
}
"""The paper's Table 3 (one action of the real robot)."""


def policy_rollout(cfg, snn, episodes: int, *, seed: int = 777, envs: int = 1):
    """``episodes`` episodes of the SNN policy (fixed seeds from ``seed``), ``envs`` at a time
    in lockstep (the returns do not depend on it: each episode has its own action stream)."""
    from rivc.envs import make_env
    from rivc.runtime.rollout import run_episodes
    from rivc.runtime.sampler import SoftmaxPolicy
    from rivc.seeding import derive_seed, episode_seeds

    pool = [make_env(cfg.env, horizon=cfg.horizon, options=cfg.env_options)
            for _ in range(max(1, min(envs, episodes)))]
    seeds, action_seeds = episode_seeds(derive_seed(seed), episodes)
    try:
        return run_episodes(pool, SoftmaxPolicy(snn, beta=cfg.beta, episode_seeds=action_seeds),
                            seeds=seeds)
    finally:
        for env in pool:
            env.close()


def policy_states(cfg, snn, episodes: int) -> Tensor:
    """The observations of ``episodes`` episodes of the SNN policy (fixed seeds)."""
    return torch.as_tensor(policy_rollout(cfg, snn, episodes).transitions.obs)


SCORE_SEED = 778
"""The seed of the closed-loop score's episodes (another than the states' 777)."""


def neurobench_section(cfg, snn, obs: Tensor, score_episodes: int, progress=print) -> dict:
    """NeuroBench's metrics of ``snn`` on ``obs`` beside rivc's counts (``rows``; ``error``
    instead when the extra is missing) and the closed-loop score of ``score_episodes``
    episodes (``score``)."""
    from rivc.extras import MissingExtra
    from rivc.learn import neurobench as nbm

    progress(f"closed-loop score: {score_episodes} episodes of the SNN policy")
    from rivc.envs.registry import SPACES_TWIN

    # a task with hardware runs one episode at a time (one robot), a simulated one 16 at once
    ro = policy_rollout(cfg, snn, score_episodes, seed=SCORE_SEED,
                        envs=1 if cfg.env in SPACES_TWIN else 16)
    section = {"score": nbm.closed_loop_score(ro.episode_returns), "score_source": nbm.SCORE_SOURCE}
    progress(f"NeuroBench's metrics on {len(obs)} states")
    try:
        metrics = nbm.neurobench_metrics(snn, obs)
        rows = nbm.comparison_rows(metrics, nbm.rivc_counts(snn, obs))
    except MissingExtra as err:
        return {**section, "error": str(err)}
    except Exception as err:  # another neurobench, a spike check that failed: say it, keep the rest
        return {**section, "error": f"NeuroBench's metrics failed: {type(err).__name__}: "
                                    f"{' '.join(str(err).split())[:300]}"}
    return {**section, "version": metrics["version"], "metrics": metrics, "rows": rows}


def _fpnn_rows(qnet, obs1: Tensor, n_macs: int, repeats: int, tmp: Path) -> list[dict]:
    e = n_macs * ENERGY_PJ["fp32_mac"] / 1e3
    rows = [report_row("FPNN, torch (CPU)", median_latency(torch.no_grad()(qnet), obs1, repeats),
                 f"{n_macs:,} MACs", e, "QNet.forward: θq in float32, Q(W) redone per call")]
    try:
        from rivc.deploy.onnx import export_onnx, load_onnx

        path = export_onnx(qnet, tmp / "policy.onnx", obs_shape=tuple(obs1.shape[1:]))
        pol = load_onnx(path)
        rows.append(report_row("FPNN, onnxruntime (CPU)", median_latency(pol, obs1, repeats),
                         f"{n_macs:,} MACs", e, "the ONNX export"))
    except ImportError as err:
        rows.append(report_row("FPNN, onnxruntime (CPU)", None, "", None, f"not run: {err}"))
    return rows


def _on_chip_grid(cfg, qnet, profile: str, obs: Tensor):
    """θq as chip ``profile`` takes it: the QNN on its grid, or the net post-training quantized
    onto it (:mod:`rivc.learn.ptq`), a ReLU net calibrated on the report's states; the net
    itself when that is refused (the chip's rows then say why)."""
    from rivc.learn.config import chip_input_bounds
    from rivc.learn.ptq import needs_post_quantization, post_quantize

    if not needs_post_quantization(qnet, profile):
        return qnet
    try:
        bounds = chip_input_bounds(cfg.replace(profile=profile), tuple(obs.shape[1:]))
        return post_quantize(qnet, obs if qnet.activation == "relu" else None, profile=profile,
                             input_bounds=bounds, percentile=cfg.norm_percentile)
    except ValueError:
        return qnet


def hardware_report(run_dir: Path, *, repeats: int = 200, episodes: int = 2,
                    score_episodes: int = 50, progress=print) -> dict:
    """Measure every target for the run in ``run_dir``; write ``hardware_report.md`` and
    ``hardware_report.json`` there; return the report."""
    import tempfile

    from rivc.learn.evaluate import load_run

    run_dir = Path(run_dir)
    cfg, snn, qnet = load_run(run_dir)
    if qnet is None:
        raise ValueError(f"{run_dir} is an R-STDP run: it has no FPNN/QNN to compare")
    torch.set_num_threads(1)
    progress(f"collecting states: {episodes} episodes of the SNN policy")
    obs = policy_states(cfg, snn, episodes)
    obs1 = obs[:1]
    n_macs = macs(snn, tuple(obs.shape[1:]))
    progress(f"timing each target at batch 1 ({repeats} calls each)")
    with tempfile.TemporaryDirectory() as tmp:
        rows = _fpnn_rows(qnet, obs1, n_macs, repeats, Path(tmp))
    ops = snn_ops(snn, obs)
    e = (ops["input_macs"] * ENERGY_PJ["fp32_mac"] + ops["synaptic_ops"] * ENERGY_PJ["fp32_add"])
    rows.append(report_row("SNN, rivc simulator (CPU)", median_latency(snn, obs1, repeats),
                     f"{ops['input_macs']:,} MACs + {ops['synaptic_ops']:,.0f} synaptic ACs",
                     e / 1e3, f"T = {snn.timesteps}, {snn.neuron.name} neurons"))
    for chip in chip_backends().values():
        if chip.report_rows is not None:
            rows += chip.report_rows(_on_chip_grid(cfg, qnet, chip.profile, obs), obs, obs1,
                                     repeats, progress)
    report = {"run": str(run_dir), "env": cfg.env, "method": cfg.method, "states": len(obs),
              "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, torch "
                         f"threads 1", "energy_source": ENERGY_SOURCE, "rows": rows,
              "paper_table3": PAPER_TABLE3}
    if isinstance(snn, SNN):
        report["neurobench"] = neurobench_section(cfg, snn, obs, score_episodes, progress)
    atomic_write_text(run_dir / "hardware_report.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(run_dir / "hardware_report.md", to_markdown(report))
    return report


def _fmt(v, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def to_markdown(report: dict) -> str:
    lines = [f"# Hardware report: {report['env']}, {report['method']}", "",
             f"Per action at batch 1, on {report['machine']}; operations averaged over "
             f"{report['states']} states of the SNN policy.", "",
             "| target | latency (ms) | operations per action | energy estimate (nJ) | "
             "power (mW) | note |", "|---|---|---|---|---|---|"]
    for r in report["rows"]:
        lines.append(f"| {r['target']} | {_fmt(r['latency_ms'], '.3f')} | {r['ops'] or '—'} | "
                     f"{_fmt(r['energy_nj'], '.2f')} | {_fmt(r['power_mw'], '.1f')} | "
                     f"{r['note']} |")
    t3 = report["paper_table3"]
    lines += ["", "The paper's Table 3 (the real robot, one action):", "",
              "| device | latency (ms) | power (mW) |", "|---|---|---|"]
    lines += [f"| {v['device']} | {v['latency_ms']:.0f} | {v['power_mw']:.0f} |"
              for v in t3.values()]
    lines += ["", f"Energy estimates: {report['energy_source']}. They count arithmetic only and "
              "compare the targets' work; they are not measurements of any device.", ""]
    if "neurobench" in report:
        lines += neurobench_markdown(report["neurobench"])
    return "\n".join(lines)


def _num(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and abs(v) < 1:
        return f"{v:.4f}"
    return f"{v:,.0f}" if isinstance(v, (int, float)) else str(v)


def _risk(v) -> str:
    return "— (fewer than 20 episodes)" if v is None else f"{v:.2f}"


def neurobench_markdown(nb: dict) -> list[str]:
    """The report's NeuroBench section: its metrics beside rivc's counts, and the score."""
    lines = ["## NeuroBench", ""]
    if "error" in nb:
        lines += [f"Not run: {nb['error']}", ""]
    else:
        m = nb["metrics"]
        lines += [f"neurobench {nb['version']}, on the SNN (T = {m['timesteps']}) over the same "
                  f"{m['states']} states; operations and membrane updates per action.", "",
                  "| NeuroBench metric | NeuroBench | rivc | where they differ |",
                  "|---|---|---|---|"]
        lines += [f"| {r['metric']} | {_num(r['neurobench'])} | {r['rivc']} | {r['note']} |"
                  for r in nb["rows"]]
        lines.append("")
    s = nb["score"]
    lines += [f"Closed-loop score over {s['episodes']} episodes of the SNN policy: avg "
              f"{s['avg']:.2f}, std {s['std']:.2f}, risk {_risk(s['risk'])} "
              f"({nb['score_source']}).", ""]
    return lines


def print_table(report: dict) -> None:
    for r in report["rows"]:
        print(f"{r['target']:<32} {_fmt(r['latency_ms'], '9.3f')} ms  {r['ops']:<40} "
              f"{_fmt(r['energy_nj'], '9.2f')} nJ  {r['note']}")
    nb = report.get("neurobench")
    if nb is not None:
        for r in nb.get("rows", []):
            print(f"NeuroBench {r['metric']:<19} {_num(r['neurobench']):>12}   rivc {r['rivc']}")
        if "error" in nb:
            print(f"NeuroBench: not run: {nb['error']}")
        s = nb["score"]
        print(f"closed-loop score ({s['episodes']} episodes): avg {s['avg']:.2f}, std "
              f"{s['std']:.2f}, risk {_risk(s['risk'])}")
    t3 = report["paper_table3"]
    print("paper Table 3: " + "; ".join(f"{v['device']} {v['latency_ms']:.0f} ms, "
                                        f"{v['power_mw']:.0f} mW" for v in t3.values()))
