"""The Akida backend's parts that need PyTorch or the engine: the fit check, the export and the
report rows (registered, without importing this module, by :mod:`rivc.learn.akida_chip`)."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import torch
from torch import Tensor

from rivc.learn.akida import AkidaError, check_fit, plan, qnn_levels, to_policy
from rivc.learn.backends import FitLine, FitResult
from rivc.learn.costs import ENERGY_PJ, fan_out_ops, layer_geometry, median_latency, report_row
from rivc.learn.quant import QConv2d
from rivc.runtime.akida_policy import AkidaPolicy, load_akida_model

CHIP = "akd1000"
"""The one chip of the engine's mapper this backend checks against."""


def fit_run(qnet, obs_shape: tuple[int, ...]) -> FitResult:
    """θq of a run against AKD1000: rivc's plan layer by layer, then the engine's mapper."""
    errors: list = []
    try:
        plan(qnet, obs_shape, errors=errors)
    except (AkidaError, TypeError) as e:
        return False, [FitLine("network", False, f"rivc: {e}")]
    if errors:
        bad = dict(errors)
        lines = [FitLine("input", False, f"rivc: {bad['input']}")] if "input" in bad else []
        return False, lines + [FitLine(f"layer {i} ({type(la).__name__})", i not in bad,
                                       f"rivc: {bad[i]}" if i in bad else "rivc: exact")
                               for i, la in enumerate(qnet.layers)]
    return check_fit(to_policy(qnet, obs_shape), chip=CHIP)


def fit_file(path: Path) -> FitResult:
    """An engine model (``.fbz``) or a ``rivc-akida`` policy file against AKD1000."""
    if path.suffix == ".fbz":
        from rivc.io import read_bounded

        return check_fit(load_akida_model(read_bounded(path, "policy"), trusted=False), chip=CHIP)
    from rivc.runtime.formats import load_policy_file

    policy = load_policy_file(path)
    if not isinstance(policy, AkidaPolicy):
        raise ValueError(f"{path} is a {policy.FORMAT} policy (θs); deploy check needs a run "
                         "directory (θq) or an Akida policy")
    return check_fit(policy, chip=CHIP)


def export(qnet, obs_shape: tuple[int, ...], out: Path) -> str:
    """Write θq's ``.fbz`` model to ``out``; one line on its input encoding and decoding."""
    from rivc.io import atomic_write_bytes

    policy = to_policy(qnet, obs_shape)
    atomic_write_bytes(out, policy.fbz)
    enc = (f"uint8 frames [H, W, C] = {list(policy.obs_shape[1:]) + [policy.obs_shape[0]]}"
           if policy.encoding == "frames" else
           f"4-bit input data: q = clip(round({policy.inputs.levels}·x/b), ±"
           f"{policy.inputs.levels}) with b = {list(policy.inputs.bounds)}, as [q⁺, q⁻]")
    return f"wrote {out}: input {enc}; P = {policy.decode_scale:.6g} × the last layer's sums"


def akida_ops(qnet, obs: Tensor) -> dict:
    """Per action on Akida: the input layer's MACs and one accumulate per non-zero activation
    event and outgoing synapse (mean over ``obs``)."""
    layers = [("conv" if isinstance(la, QConv2d) else "linear", la.weight.detach(),
               getattr(la, "stride", 1), getattr(la, "padding", 0)) for la in qnet.layers]
    geo = layer_geometry(layers, tuple(obs.shape[1:]))
    levels = qnn_levels(qnet, obs)[:-1]
    ev = torch.zeros(len(obs), dtype=torch.float64)
    for (kind, w, stride, pad, _), a in zip(geo[1:], levels):
        a = (a > 0).to(torch.float64)
        ev += fan_out_ops(kind, w, stride, pad, a.flatten(1) if kind == "linear" else a)
    return {"input_macs": int(geo[0][4] * geo[0][1][0].numel()), "event_ops": float(ev.mean())}


def report_rows(qnet, obs: Tensor, obs1: Tensor, repeats: int, progress=print) -> list[dict]:
    """The engine in software, and the board when one is present."""
    try:
        policy = to_policy(qnet, tuple(obs1.shape[1:]))
    except (AkidaError, TypeError) as err:
        return [report_row("Akida engine (software)", None, "", None,
                           f"no exact Akida model: {err}")]
    except ImportError as err:
        return [report_row("Akida engine (software)", None, "", None, f"not run: {err}")]
    ops = akida_ops(qnet, obs)
    e = (ops["input_macs"] * ENERGY_PJ["int8_mac"] + ops["event_ops"] * ENERGY_PJ["int8_add"])
    text = f"{ops['input_macs']:,} MACs + {ops['event_ops']:,.0f} event ACs"
    rows = [report_row("Akida engine (software, CPU)", median_latency(policy, obs1, repeats),
                       text, e / 1e3, "the engine's software backend; integer ops")]
    board = _board_row(policy, obs1, repeats, text)
    if board is not None:
        rows.append(board)
    return rows


POWER_METER_PERIOD_S = 0.14
"""The AKD1000 board's power meter updates about every 140 ms: a power figure from a short
inference rests on a sample or two."""
MIN_POWER_SAMPLES = 10
"""Power samples a board's figure should rest on; the board row runs a batched inference long
enough for this many (with a margin: about 1.7 s), and says when it got fewer."""


def power_reading(metrics, events) -> dict:
    """The board's power during its last inference, by the rule of ``akida.Statistics``
    (the meter's events between ``inference_start`` and ``inference_end``, the first one
    dropped), with the number of samples it rests on: ``{"power_mw", "samples",
    "duration_s", "frames", "energy_uj_per_frame"}``; power and energy ``None`` below two
    events in the window."""
    names = getattr(metrics, "names", ())
    if "inference_start" not in names:
        return {"power_mw": None, "samples": 0, "duration_s": None, "frames": None,
                "energy_uj_per_frame": None}
    start, end = metrics["inference_start"], metrics["inference_end"]
    frames, duration = metrics["inference_frames"], (end - start) / 1000
    powers = [e.power for e in (events or ()) if start <= e.ts <= end][1:]
    avg = sum(powers) / len(powers) if powers else None
    energy = None if avg is None or not frames else avg * duration / frames * 1e3  # mW·s → µJ
    return {"power_mw": avg, "samples": len(powers), "duration_s": duration, "frames": frames,
            "energy_uj_per_frame": energy}


def _board_row(policy: AkidaPolicy, obs1: Tensor, repeats: int, text: str) -> dict | None:
    """The model on the first Akida device, with its power meter; ``None`` without a board.
    The latency is the median of single calls; the power comes from one batched inference
    of about ``MIN_POWER_SAMPLES`` meter periods, and the row says how many samples back it."""
    akida = __import__("akida")
    devices = akida.devices()
    if not devices:
        return None
    dev = devices[0]
    on_chip = dataclasses.replace(policy, device="auto")
    try:
        dev.soc.power_measurement_enabled = True
        time.sleep(1)  # the power log needs a moment to fill (BrainChip's own CLI waits too)
    except Exception:  # boards without a power meter (no soc) raise here
        pass
    lat = median_latency(on_chip, obs1, repeats)
    power = _power_window(on_chip, obs1, per_frame_s=lat)
    return report_row(f"Akida {dev.version} (board)", lat, text, None,
                      "measured on the board; " + power_note(power), power["power_mw"])


MAX_POWER_FRAMES = 1 << 20
"""The most frames one batched inference for the power meter runs."""


def _power_window(policy: AkidaPolicy, obs1: Tensor, *, per_frame_s: float,
                  tries: int = 3) -> dict:
    """One batched inference of ``obs1`` long enough for :data:`MIN_POWER_SAMPLES` meter
    periods, from a guess of the seconds per frame (a single call's latency, which a batch
    beats); when the batch's own duration was too short, the next try scales the frames by
    it, up to ``tries`` batches."""
    want_s = MIN_POWER_SAMPLES * POWER_METER_PERIOD_S * 1.2
    frames = max(1, math.ceil(want_s / max(per_frame_s, 1e-7)))
    power: dict = {}
    for _ in range(tries):
        frames = min(frames, MAX_POWER_FRAMES)
        policy.model.forward(policy.encode(obs1.expand(frames, *obs1.shape[1:]).numpy()))
        power = power_reading(policy.model.metrics, getattr(policy.model, "power_events", None))
        took = power["duration_s"]
        if power["samples"] >= MIN_POWER_SAMPLES or frames == MAX_POWER_FRAMES or not took:
            break
        frames = math.ceil(frames * want_s / took)
    return power


def power_note(power: dict) -> str:
    """How many meter samples a board's power figure rests on, in words."""
    n = power["samples"]
    if power["power_mw"] is None:
        return f"no power reading ({n} samples in {power['duration_s'] or 0:.2f} s)"
    few = "" if n >= MIN_POWER_SAMPLES else f"; fewer than {MIN_POWER_SAMPLES}: a rough figure"
    return (f"power: mean of {n} meter samples over {power['duration_s']:.2f} s "
            f"({power['frames']} frames, ~{POWER_METER_PERIOD_S * 1e3:.0f} ms apart){few}")
