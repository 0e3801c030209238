"""``rivc experiment``: the paper's experiments as grids of runs, and their report.

::

    rivc experiment methods   [--scale quick|paper|tiny] [--seeds 0 1 2 3 4] [--workers N]
    rivc experiment bits      ...                     (Fig. 9, ideal and cap8 profiles)
    rivc experiment agreement ...                     (Fig. 10)
    rivc experiment robot     ...                     (Fig. 11–12, PanTilt-v0)
    rivc experiment all       ...                     (every run of the four)
    rivc experiment report    [--out DIR]             (report.md, figures; also after each run)

``rivc compare`` is ``rivc experiment methods`` (:func:`add_arguments` with ``experiment``).
``--preset`` is the old spelling of ``--scale``, still accepted with a note.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rivc.experiments.suites import EXPERIMENTS, SCALES

COMMANDS = (*EXPERIMENTS, "all", "report")
DEFAULT_SCALE = "quick"
DEPRECATED_PRESET = ("rivc experiment: --preset is deprecated, it is the scale: use --scale "
                     "{scale}")


def add_arguments(p: argparse.ArgumentParser, *, experiment: str | None = None) -> None:
    """The options of ``rivc experiment``; with ``experiment``, that one without naming it
    (``rivc compare``)."""
    if experiment is None:
        p.add_argument("experiment", choices=COMMANDS, help="which experiment (see above)")
    else:
        p.set_defaults(experiment=experiment)
    p.add_argument("--scale", choices=SCALES, default=None,
                   help="quick: the *-quick presets (a 2-core CPU); paper: the paper's Table 2 "
                        f"(a GPU); tiny: seconds (tests) [default: {DEFAULT_SCALE}]")
    p.add_argument("--preset", choices=SCALES, default=None, dest="old_scale",
                   help="deprecated spelling of --scale")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4],
                   help="seeds of every run [default: 0 1 2 3 4]")
    p.add_argument("--workers", type=int, default=None,
                   help="processes on this machine, each run single-threaded [default: the "
                        "number of cores]")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run on the Ray cluster at ADDRESS instead (extra 'cluster'; "
                        "'local' starts one here)")
    p.add_argument("--tasks", nargs="+", default=None,
                   help="only these tasks (CartPole-v1, VisualServo-v0, PanTilt-v0)")
    p.add_argument("--methods", nargs="+", default=None, help="only these methods")
    p.add_argument("--beside", type=Path, nargs="+", default=None, metavar="DIR",
                   help="report: also write side_by_side.md, every claim of this grid and of "
                   "these grids (their report.json) in one row, one column each")
    p.add_argument("--neuron", default=None, metavar="RULE",
                   help="every run's IF neuron (paper: Eq. 17; default: the preset's, "
                   "rate-exact); give its own --out (default runs/experiments-neuron-RULE)")
    p.add_argument("--chip", default=None, metavar="NAME",
                   help="run on a chip backend (akida): every run trains on its profile and "
                   "the methods it takes collect on it (methods, agreement); give its own "
                   "--out (default runs/experiments-NAME)")
    p.add_argument("--device", default=None,
                   help="torch device of every run's learner (cuda for --scale paper) "
                        "[default: each preset's, cpu]")
    p.add_argument("--out", type=Path, default=None,
                   help="the grid's folder, shared by the experiments [default: "
                        "runs/experiments; with --chip NAME runs/experiments-NAME]")


def scale_of(args: argparse.Namespace) -> str:
    """``--scale``, or the deprecated ``--preset`` (with a note on stderr)."""
    if args.old_scale is None:
        return args.scale or DEFAULT_SCALE
    if args.scale is not None and args.scale != args.old_scale:
        raise ValueError(f"--preset {args.old_scale} and --scale {args.scale} disagree; "
                         "--preset is the old spelling of --scale, give only --scale")
    print(DEPRECATED_PRESET.format(scale=args.old_scale), file=sys.stderr, flush=True)
    return args.old_scale


def run(args: argparse.Namespace) -> int:
    from rivc.experiments.grid import run_grid
    from rivc.experiments.report import write_report
    from rivc.experiments.suites import experiment_specs

    log = lambda s: print(s, flush=True)  # noqa: E731
    scale = scale_of(args)
    chip, neuron = getattr(args, "chip", None), getattr(args, "neuron", None)
    if args.out is None:
        args.out = Path("runs/experiments" + (f"-{chip}" if chip else "")
                        + (f"-neuron-{neuron}" if neuron else ""))
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    if args.experiment != "report":
        names = EXPERIMENTS if args.experiment == "all" else (args.experiment,)
        specs = []
        for name in names:
            specs += experiment_specs(name, scale=scale, seeds=tuple(args.seeds),
                                      tasks=tuple(args.tasks) if args.tasks else None,
                                      methods=tuple(args.methods) if args.methods else None,
                                      device=args.device, chip=chip, neuron=neuron)
        specs = list(dict.fromkeys(specs))
        if chip:
            from rivc.experiments.suites import chip_fallbacks

            for line in chip_fallbacks(specs, chip):
                log(line)
        try:
            run_grid(specs, args.out, workers=args.workers, ray_address=args.ray, progress=log)
        except RuntimeError as e:  # some runs failed: report the others, then say so
            write_report(args.out, progress=log)
            print(f"rivc experiment: error: {e}", file=sys.stderr)
            return 1
    write_report(args.out, progress=log)
    if getattr(args, "beside", None):
        from rivc.experiments.report import write_side_by_side

        write_side_by_side(args.out, list(args.beside), progress=log)
    return 0
