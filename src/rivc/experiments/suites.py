"""The paper's experiments as grids of runs (docs/reproduction.md).

============  ==========================================================================
methods       Fig. 8: the methods on CartPole, the visual servo and the pan/tilt task
bits          Fig. 9: RIVC at k = 2, 4, 8, 16, 32 on CartPole and the visual servo, with the
              ``ideal`` profile and the ``cap8`` chip (weights/activations ≤ 8 bits)
agreement     Fig. 10: the agreement rate per iteration of RIVC, its two ablations and DRL2SNN
robot         Fig. 11–12: RIVC against DRL2SNN on PanTilt-v0, figure-8 and random trajectory
============  ==========================================================================

Every experiment takes a scale (``quick``: the ``*-quick`` presets, a 2-core CPU; ``paper``:
the paper's Table 2, a GPU; ``tiny``: seconds, for tests) and a list of seeds; runs are
shared between experiments when they are the same run (:mod:`rivc.experiments.grid`).
"""

from __future__ import annotations

import functools

from rivc.experiments.grid import RunSpec

EXPERIMENTS = ("methods", "bits", "agreement", "robot")
SCALES = ("quick", "paper", "tiny")

TASK_PRESETS = {
    "tiny": {"CartPole-v1": "tiny", "VisualServo-v0": "tiny-visual-servo",
             "PanTilt-v0": "tiny-pan-tilt"},
    "quick": {"CartPole-v1": "cartpole-quick", "VisualServo-v0": "visual-servo-quick",
              "PanTilt-v0": "pan-tilt-quick"},
    "paper": {"CartPole-v1": "paper", "VisualServo-v0": "visual-servo-paper",
              "PanTilt-v0": "pan-tilt-paper"},
}
"""The preset of each task at each scale."""

METHODS_COMPARED = ("rivc", "rivc-no-gio", "rivc-no-quant", "drl2snn", "drl2snn-nobias",
                    "fpnn-cvi", "r-stdp")
"""Fig. 8's methods, with both DRL2SNN variants (the paper's has a bias): the runs of
``rivc experiment methods`` (and ``rivc compare``), the curves and colours of the report."""

AGREEMENT_METHODS = ("rivc", "rivc-no-gio", "rivc-no-quant", "drl2snn")
"""Fig. 10's methods: the runs of ``rivc experiment agreement``, the boxes of its figure."""
AGREEMENT_PAIRS = (("rivc", "drl2snn"), ("rivc", "rivc-no-gio"), ("rivc", "rivc-no-quant"))
"""The pairs of Fig. 10 whose agreement rates are compared by a two-sided test."""

BITS = (2, 4, 8, 16, 32)
BIT_PROFILES = ("ideal", "cap8")
TRAJECTORIES = ("figure8", "random")


def _specs(presets, methods, seeds, variant="", **overrides) -> list[RunSpec]:
    return [RunSpec(p, m, s, variant, dict(overrides)) for p in presets for m in methods
            for s in seeds]


CHIP_BITS_ON_GRID = 4
"""On a chip (``--chip``), RIVC up to this many bits trains on the chip's grids (k = 4 is the
methods experiment's chip run); finer QNNs are trained as they are and quantized onto the
chip after training (the backend's ``post_training_profile``)."""


def bit_variant(bits: int, profile: str, *, post_training: str | None = None) -> tuple[str, dict]:
    """(variant name, overrides) of RIVC at ``bits`` on ``profile``; the default (4 bits,
    ideal) has no variant name, so it is the methods experiment's RIVC run. ``cap8`` changes
    nothing up to 8 bits, so those are the ``ideal`` runs. A chip's own profile
    (``post_training``: its post-training profile): up to 4 bits on its grids (4: the methods
    run), finer ones on ``post_training``."""
    if post_training is not None:
        if bits == CHIP_BITS_ON_GRID:
            return "", {}
        over = {"bits": bits} | ({"profile": post_training} if bits > CHIP_BITS_ON_GRID else {})
        return f"k{bits}-{profile}", over
    if profile == "cap8" and bits <= 8:
        profile = "ideal"
    if bits == 4 and profile == "ideal":
        return "", {}
    return f"k{bits}-{profile}", {"bits": bits, "profile": profile}


CHIP_EXPERIMENTS = ("methods", "agreement", "bits")
"""The experiments that run on a chip (``--chip``)."""

CHIP_TASK_PRESETS = {"tiny": {"tiny-visual-servo": "tiny-visual-servo-akida",
                              "tiny-pan-tilt": "tiny-pan-tilt-akida"},
                     "quick": {"visual-servo-quick": "visual-servo-akida-quick",
                               "pan-tilt-quick": "pan-tilt-akida-quick"},
                     "paper": {"visual-servo-paper": "visual-servo-akida-paper",
                               "pan-tilt-paper": "pan-tilt-akida-paper"}}
"""The chip-mappable preset of each image task (odd frame sizes, 'same' padding the chip
takes; docs/deploy.md); CartPole and the tiny presets map as they are."""


def experiment_specs(name: str, *, scale: str = "quick", seeds=(0, 1, 2, 3, 4),
                     tasks: tuple[str, ...] | None = None,
                     methods: tuple[str, ...] | None = None,
                     device: str | None = None, chip: str | None = None,
                     neuron: str | None = None) -> list[RunSpec]:
    """The runs of experiment ``name`` (``tasks`` and ``methods`` narrow the grid; ``device``
    is the learners' torch device, which does not name a run). ``chip``: a chip backend's
    name (``akida``): every run trains on its profile; the methods it takes collect their
    samples on it (``--runtime``), the others (FPNN-CVI, R-STDP) on the simulator, their logged
    SNN on the chip's grid. ``neuron``: every run's IF rule (``paper``: Eq. 17, the agreement
    the paper's own simulation would have seen)."""
    specs = _experiment_specs(name, scale, seeds, tasks, methods, chip)
    if chip is not None:
        specs = _on_chip(name, scale, specs, chip)
    if neuron is not None:
        from rivc.runtime.neuron import get_neuron

        get_neuron(neuron)
        specs = [RunSpec(s.preset, s.method, s.seed, s.variant, {**s.overrides, "neuron": neuron})
                 for s in specs]
    if device is None:
        return specs
    return [RunSpec(s.preset, s.method, s.seed, s.variant, {**s.overrides, "device": device})
            for s in specs]


def _on_chip(name: str, scale: str, specs: list[RunSpec], chip: str) -> list[RunSpec]:
    from rivc.learn.backends import chip_backends
    from rivc.learn.methods import get_method

    backends = chip_backends()
    if chip not in backends:
        raise ValueError(f"chip must be one of {sorted(backends)}, got {chip!r}")
    if name not in CHIP_EXPERIMENTS:
        raise ValueError(f"experiment {name!r} does not run on a chip; these do: "
                         f"{list(CHIP_EXPERIMENTS)}")
    backend = backends[chip]
    swap = CHIP_TASK_PRESETS.get(scale, {})
    out = []
    for s in specs:
        keep = s.overrides.get("profile") == backend.post_training_profile
        over = {**s.overrides, "profile": s.overrides["profile"] if keep else backend.profile}
        spec = RunSpec(swap.get(s.preset, s.preset), s.method, s.seed, s.variant, over)
        if backend.accepts(get_method(s.method)) and _maps(spec, backend.name):
            spec = RunSpec(spec.preset, spec.method, spec.seed, spec.variant,
                           {**over, "runtime": backend.name})
        out.append(spec)
    return out


def _maps(spec: RunSpec, runtime: str) -> bool:
    """Whether ``spec``'s net maps onto the chip (:func:`why_not_on_chip`)."""
    return why_not_on_chip(spec, runtime) is None


def why_not_on_chip(spec: RunSpec, runtime: str) -> str | None:
    """Why ``spec``'s net does not map onto the chip of ``runtime`` (DRL2SNN's first-layer bias
    does not on frames), or ``None`` when it does; a run that does not collects on the
    simulator, on the chip's grid. Decided once per (preset, method, settings): the seed
    does not change the net's structure."""
    over = tuple(sorted((k, repr(v)) for k, v in spec.overrides.items()))
    return _why_not(spec.preset, spec.method, spec.variant, over, runtime,
                    RunSpec(spec.preset, spec.method, 0, spec.variant, dict(spec.overrides)))


@functools.lru_cache(maxsize=256)
def _why_not(preset, method, variant, over, runtime, spec: RunSpec) -> str | None:
    from rivc.learn.config import resolve
    from rivc.learn.learners import check_buildable
    from rivc.runtime.collector import task_spaces

    cfg = resolve(spec.config().replace(runtime=runtime))
    try:
        check_buildable(cfg, task_spaces(cfg.task))
    except ValueError as err:
        return str(err)
    return None


def chip_fallbacks(specs: list[RunSpec], chip: str) -> list[str]:
    """One line per (preset, method) of a chip grid that the chip's backend takes but whose
    net does not map, so that it collects on the simulator: what it is and why."""
    from rivc.learn.backends import chip_backends
    from rivc.learn.methods import get_method

    backend = chip_backends()[chip]
    lines = {}
    for s in specs:
        if s.overrides.get("runtime") == backend.name or not backend.accepts(get_method(s.method)):
            continue
        why = why_not_on_chip(s, backend.name)
        if why is not None:
            lines.setdefault((s.preset, s.method, s.variant),
                             f"{s.method} on {s.preset}: collected by rivc's simulator on the "
                             f"{s.overrides.get('profile')} grid, not by the {chip} engine: {why}")
    return list(lines.values())


def _experiment_specs(name, scale, seeds, tasks, methods, chip=None) -> list[RunSpec]:
    if name not in EXPERIMENTS:
        raise ValueError(f"experiment must be one of {EXPERIMENTS}, got {name!r}")
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
    seeds = tuple(seeds)
    if not seeds or any(not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"seeds must be non-negative integers, got {list(seeds)}")
    presets = TASK_PRESETS[scale]
    pick = _picker(presets, tasks)
    if name == "methods":
        return _specs(pick(("CartPole-v1", "VisualServo-v0", "PanTilt-v0")),
                      methods or METHODS_COMPARED, seeds)
    if name == "agreement":
        return _specs(pick(("CartPole-v1",)), methods or AGREEMENT_METHODS, seeds)
    if name == "bits":
        return _bits_specs(pick, seeds, chip)
    specs = []
    for trajectory in TRAJECTORIES:
        variant, over = ("", {}) if trajectory == "figure8" else (
            "random", {"env_options": ("trajectory=random",)})
        specs += _specs(pick(("PanTilt-v0",)), methods or ("rivc", "drl2snn"), seeds, variant,
                        **over)
    return specs


def _bits_specs(pick, seeds, chip) -> list[RunSpec]:
    """Fig. 9's runs: RIVC at every k on ``ideal`` and ``cap8``, or on a chip's own profile
    (its grids up to 4 bits, post-training quantization above)."""
    out = []
    profiles, ptq = BIT_PROFILES, None
    if chip is not None:
        from rivc.learn.backends import chip_backends

        backend = chip_backends().get(chip)
        if backend is not None:
            profiles, ptq = (backend.profile,), backend.post_training_profile
    for profile in profiles:
        for bits in BITS:
            variant, over = bit_variant(bits, profile, post_training=ptq)
            out += _specs(pick(("CartPole-v1", "VisualServo-v0")), ("rivc",), seeds,
                          variant, **over)
    return list(dict.fromkeys(out))  # k = 4 is listed once per profile


def _picker(presets: dict, tasks):
    def pick(default: tuple[str, ...]) -> list[str]:
        chosen = default if tasks is None else tuple(t for t in default if t in tasks)
        if tasks is not None and not chosen:
            raise ValueError(f"tasks {list(tasks)} are not in this experiment (it has "
                             f"{list(default)})")
        return [presets[t] for t in chosen]
    return pick
