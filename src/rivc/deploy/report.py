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
"""

from __future__ import annotations

import json
import platform
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from rivc.io import atomic_write_text
from rivc.runtime.geometry import conv_hw

ENERGY_PJ = {"fp32_mac": 3.7 + 0.9, "fp32_add": 0.9, "int8_add": 0.03, "int8_mac": 0.2 + 0.03}
"""Energy per operation (pJ), 45 nm CMOS: M. Horowitz, "Computing's energy problem (and what we
can do about it)", ISSCC 2014 — fp32 multiply 3.7 pJ, fp32 add 0.9 pJ, 8-bit integer multiply
0.2 pJ, 8-bit integer add 0.03 pJ."""
ENERGY_SOURCE = ("M. Horowitz, ISSCC 2014, 45 nm: fp32 mult 3.7 pJ, fp32 add 0.9 pJ, int8 mult "
                 "0.2 pJ, int8 add 0.03 pJ (arithmetic only, no memory access)")

PAPER_TABLE3 = {
    "fpnn": {"device": "Raspberry Pi 4 (FPNN)", "latency_ms": 205.0, "power_mw": 61.0},
    "snn": {"device": "Akida AKD1000 (SNN)", "latency_ms": 40.0, "power_mw": 4.0},
}
"""The paper's Table 3 (one action of the real robot)."""


def median_latency(fn, obs: Tensor, repeats: int) -> float:
    """Median seconds of ``fn(obs)`` over ``repeats`` calls after 3 warm-up calls."""
    for _ in range(3):
        fn(obs)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(obs)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _layer_geometry(layers, obs_shape) -> list[tuple[str, Tensor, int, int, int]]:
    """(kind, weight, stride, padding, number of outputs) of each layer."""
    hw = tuple(obs_shape[1:]) if len(obs_shape) == 3 else None
    out = []
    for kind, w, stride, pad in layers:
        if kind == "conv":
            k = w.shape[-1]
            hw = conv_hw(hw, k, stride, pad)
            out.append((kind, w, stride, pad, w.shape[0] * hw[0] * hw[1]))
        else:
            out.append((kind, w, 1, 0, w.shape[0]))
    return out


def _snn_layers(snn) -> list:
    return [(la.kind, la.weight, la.stride, la.padding) for la in snn.layers]


def macs(snn, obs_shape) -> int:
    """Multiply-accumulates of one dense forward pass of the network (FPNN / QNN)."""
    return sum(n_out * w[0].numel() for _, w, _, _, n_out in
               _layer_geometry(_snn_layers(snn), obs_shape))


def fan_out_ops(kind: str, w: Tensor, stride: int, pad: int, counts: Tensor) -> Tensor:
    """``Σ events × outgoing synapses`` into a layer, per observation, for input event counts
    ``counts[N, ...]``: every event at an input position reaches each output whose receptive
    field holds it (exactly, borders included)."""
    c = counts.to(torch.float64)
    if kind == "linear":
        return c.flatten(1).sum(1) * w.shape[0]
    ones = torch.ones((1, *w.shape[1:]), dtype=torch.float64)
    return F.conv2d(c, ones, stride=stride, padding=pad).flatten(1).sum(1) * w.shape[0]


def snn_ops(snn, obs: Tensor) -> dict:
    """Per action: layer 1's MACs and the synaptic operations of the later layers (mean over
    ``obs``), from the simulation's spike counts."""
    geo = _layer_geometry(_snn_layers(snn), tuple(obs.shape[1:]))
    counts = snn.spike_counts(obs)
    first = geo[0][4] * geo[0][1][0].numel()
    syn = torch.zeros(len(obs), dtype=torch.float64)
    for (kind, w, stride, pad, _), c in zip(geo[1:], counts):
        if kind == "linear" and c.dim() > 2:
            c = c.flatten(1)
        syn += fan_out_ops(kind, w, stride, pad, c)
    return {"input_macs": int(first), "synaptic_ops": float(syn.mean())}


def akida_ops(qnet, obs: Tensor) -> dict:
    """Per action on Akida: the input layer's MACs and one accumulate per non-zero activation
    event and outgoing synapse (mean over ``obs``)."""
    from rivc.learn.akida import qnn_levels
    from rivc.learn.quant import QConv2d

    layers = [("conv" if isinstance(la, QConv2d) else "linear", la.weight.detach(),
               getattr(la, "stride", 1), getattr(la, "padding", 0)) for la in qnet.layers]
    geo = _layer_geometry(layers, tuple(obs.shape[1:]))
    levels = qnn_levels(qnet, obs)[:-1]
    ev = torch.zeros(len(obs), dtype=torch.float64)
    for (kind, w, stride, pad, _), a in zip(geo[1:], levels):
        a = (a > 0).to(torch.float64)
        ev += fan_out_ops(kind, w, stride, pad, a.flatten(1) if kind == "linear" else a)
    return {"input_macs": int(geo[0][4] * geo[0][1][0].numel()), "event_ops": float(ev.mean())}


def _row(target: str, latency_s: float | None, ops: str, energy_nj: float | None,
         note: str = "", power_mw: float | None = None) -> dict:
    return {"target": target, "latency_ms": None if latency_s is None else latency_s * 1e3,
            "ops": ops, "energy_nj": energy_nj, "power_mw": power_mw, "note": note}


def policy_states(cfg, snn, episodes: int) -> Tensor:
    """The observations of ``episodes`` episodes of the SNN policy (fixed seeds)."""
    from rivc.envs import make_env
    from rivc.runtime.rollout import run_episodes
    from rivc.runtime.sampler import SoftmaxPolicy
    from rivc.seeding import derive_seed, episode_seeds

    env = make_env(cfg.env, horizon=cfg.horizon, options=cfg.env_options)
    seeds, action_seeds = episode_seeds(derive_seed(777), episodes)
    ro = run_episodes([env], SoftmaxPolicy(snn, beta=cfg.beta, episode_seeds=action_seeds),
                      seeds=seeds)
    env.close()
    return torch.as_tensor(ro.transitions.obs)


def _fpnn_rows(qnet, obs1: Tensor, n_macs: int, repeats: int, tmp: Path) -> list[dict]:
    e = n_macs * ENERGY_PJ["fp32_mac"] / 1e3
    rows = [_row("FPNN, torch (CPU)", median_latency(torch.no_grad()(qnet), obs1, repeats),
                 f"{n_macs:,} MACs", e, "QNet.forward: θq in float32, Q(W) redone per call")]
    try:
        from rivc.deploy.onnx import export_onnx, load_onnx

        path = export_onnx(qnet, tmp / "policy.onnx", obs_shape=tuple(obs1.shape[1:]))
        pol = load_onnx(path)
        rows.append(_row("FPNN, onnxruntime (CPU)", median_latency(pol, obs1, repeats),
                         f"{n_macs:,} MACs", e, "the ONNX export"))
    except ImportError as err:
        rows.append(_row("FPNN, onnxruntime (CPU)", None, "", None, f"not run: {err}"))
    return rows


def _akida_rows(qnet, obs: Tensor, obs1: Tensor, repeats: int) -> list[dict]:
    from rivc.learn.akida import AkidaError, to_policy

    try:
        policy = to_policy(qnet, tuple(obs1.shape[1:]))
    except (AkidaError, TypeError) as err:
        return [_row("Akida engine (software)", None, "", None, f"no exact Akida model: {err}")]
    except ImportError as err:
        return [_row("Akida engine (software)", None, "", None, f"not run: {err}")]
    ops = akida_ops(qnet, obs)
    e = (ops["input_macs"] * ENERGY_PJ["int8_mac"] + ops["event_ops"] * ENERGY_PJ["int8_add"])
    text = f"{ops['input_macs']:,} MACs + {ops['event_ops']:,.0f} event ACs"
    rows = [_row("Akida engine (software, CPU)", median_latency(policy, obs1, repeats), text,
                 e / 1e3, "the engine's software backend; integer ops")]
    board = _board_row(policy, obs1, repeats, text)
    if board is not None:
        rows.append(board)
    return rows


def _board_row(policy, obs1: Tensor, repeats: int, text: str) -> dict | None:
    """The model on the first Akida device, with its power meter; ``None`` without a board."""
    import dataclasses

    akida = __import__("akida")
    devices = akida.devices()
    if not devices:
        return None
    dev = devices[0]
    on_chip = dataclasses.replace(policy, device="auto")
    power = None
    try:
        dev.soc.power_measurement_enabled = True
        time.sleep(1)  # the power log needs a moment to fill (BrainChip's own CLI waits too)
    except Exception:  # boards without a power meter (no soc) raise here
        pass
    lat = median_latency(on_chip, obs1, repeats)
    stats = on_chip.model.statistics
    powers = getattr(stats, "powers", None) or {}
    power = powers.get("Avg")
    return _row(f"Akida {dev.version} (board)", lat, text, None,
                "measured on the board" + ("" if power else "; no power reading"), power)


def hardware_report(run_dir: Path, *, repeats: int = 200, episodes: int = 2,
                    progress=print) -> dict:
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
    rows.append(_row("SNN, rivc simulator (CPU)", median_latency(snn, obs1, repeats),
                     f"{ops['input_macs']:,} MACs + {ops['synaptic_ops']:,.0f} synaptic ACs",
                     e / 1e3, f"T = {snn.timesteps}, {snn.neuron} neurons"))
    rows += _akida_rows(qnet, obs, obs1, repeats)
    report = {"run": str(run_dir), "env": cfg.env, "method": cfg.method, "states": len(obs),
              "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, torch "
                         f"threads 1", "energy_source": ENERGY_SOURCE, "rows": rows,
              "paper_table3": PAPER_TABLE3}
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
    return "\n".join(lines)


def print_table(report: dict) -> None:
    for r in report["rows"]:
        print(f"{r['target']:<32} {_fmt(r['latency_ms'], '9.3f')} ms  {r['ops']:<40} "
              f"{_fmt(r['energy_nj'], '9.2f')} nJ  {r['note']}")
    t3 = report["paper_table3"]
    print("paper Table 3: " + "; ".join(f"{v['device']} {v['latency_ms']:.0f} ms, "
                                        f"{v['power_mw']:.0f} mW" for v in t3.values()))
