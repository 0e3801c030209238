"""The ``rivc`` command.

Options of ``train`` and ``serve`` are generated from :class:`rivc.learn.config.TrainConfig`
(and ``serve``'s network options from :class:`rivc.learn.server.ServeOptions`), those of
``edge`` from :class:`rivc.task.TaskConfig` (the task's settings, shared),
:class:`rivc.runtime.edge.EdgeOptions` and :class:`rivc.runtime.edge.RuntimeLimits`, so
``--help`` and the configuration cannot disagree (:mod:`rivc.options`). A value given on the
command line overrides the preset's. Only the chosen command's options are built, and each
command imports what it needs when it runs: ``rivc edge`` loads no training code.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

from rivc.extras import MissingExtra
from rivc.options import Parser, add_options, given
from rivc.task import TaskConfig

CONFIG_SKIP = frozenset({"preset"})


def _progress(args) -> Callable[[str], None]:
    return (lambda s: None) if getattr(args, "quiet", False) else (lambda s: print(s, flush=True))


def _positive(kind: type, name: str, *, zero: bool = False):
    """An argparse type: a finite number > 0 (>= 0 with ``zero``), named in the error."""
    import math

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v) or v < 0 or (v == 0 and not zero):
            raise argparse.ArgumentTypeError(f"{name} must be {'>= 0' if zero else '> 0'}, "
                                             f"got {text!r}")
        return v
    return parse


# ------------------------------------------------------------------------------ builders


def _config_options(p: argparse.ArgumentParser) -> None:
    from rivc.learn.config import PRESETS, TrainConfig, preset

    p.add_argument("--preset", default="cartpole-quick",
                   help=f"starting values, one of {sorted(PRESETS)} [default: cartpole-quick]")
    p.add_argument("--out", type=Path, default=None,
                   help="run directory to create [default: runs/<env>__<method>__<seed>__<time>]")
    p.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="continue the run in DIR from its last completed iteration "
                        "(only --iterations may be changed)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_options(p, TrainConfig, title="config (override the preset; defaults shown are "
                                      "cartpole-quick's)",
                shown=preset("cartpole-quick"), skip=CONFIG_SKIP)


def _build_serve(p: argparse.ArgumentParser) -> None:
    from rivc.learn.server import ServeOptions

    add_options(p, ServeOptions, title="network")
    _config_options(p)


def _build_edge(p: argparse.ArgumentParser) -> None:
    from rivc.runtime.edge import LIMITS_NOT_OPTIONS, EdgeOptions, RuntimeLimits

    add_options(p, TaskConfig, title="task (must match the learner's; without --horizon the "
                                     "edge runs the learner's T)")
    add_options(p, EdgeOptions, title="edge")
    add_options(p, RuntimeLimits, title="what this edge agrees to run",
                skip=LIMITS_NOT_OPTIONS)


def _build_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="a run directory written by `rivc train`")
    p.add_argument("--episodes", type=_positive(int, "--episodes"), default=10,
                   help="episodes per policy [default: 10]")
    p.add_argument("--seed", type=int, default=12345, help="seed of the episodes [default: 12345]")
    p.add_argument("--greedy", action="store_true",
                   help="take argmax actions instead of sampling softmax(β·P)")
    p.add_argument("--envs", type=_positive(int, "--envs"), default=None,
                   help="episodes run at once in lockstep, one policy call per step for all "
                        "[default: 16; 1 for a task with hardware]")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")


def _build_render(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="a run directory written by `rivc train`")
    p.add_argument("--out", type=Path, default=None,
                   help="GIF to write [default: RUN_DIR/episode.gif]")
    p.add_argument("--plot", type=Path, default=None,
                   help="trajectory plot [default: OUT with _trajectory.png]")
    p.add_argument("--seed", type=int, default=0, help="episode seed [default: 0]")
    p.add_argument("--greedy", action="store_true",
                   help="take argmax actions instead of sampling softmax(β·P)")
    p.add_argument("--fps", type=_positive(float, "--fps"), default=8.0,
                   help="GIF frames per second [default: 8]")


def _build_keys(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, help="folder to write (server.key, server.key_secret, "
                                          "edges/<name>.key, <name>.key_secret)")
    p.add_argument("--edges", nargs="+", default=["edge0"], metavar="NAME",
                   help="edge names [default: edge0]")
    p.add_argument("--force", action="store_true", help="replace existing keys of these edges")


def _build_compare(p: argparse.ArgumentParser) -> None:
    from rivc.experiments.cli import add_arguments

    add_arguments(p, experiment="methods")


# ------------------------------------------------------------------------------ commands


def _config(args: argparse.Namespace):
    from rivc.learn.config import TrainConfig, preset

    over = given(args, TrainConfig, skip=CONFIG_SKIP)
    if args.resume is not None:
        extra = sorted(set(over) - {"iterations"})
        if extra or args.out is not None:
            raise ValueError(f"--resume continues a run with its own config; cannot also set "
                             f"{extra or ['--out']} (only --iterations)")
        return None, over
    return preset(args.preset, **over), over


def _cmd_train(args: argparse.Namespace) -> int:
    from rivc.learn.run import default_run_dir, resume, train

    cfg, over = _config(args)
    if cfg is None:
        run_dir = resume(args.resume, iterations=over.get("iterations"), progress=_progress(args))
    else:
        run_dir = train(cfg, args.out or default_run_dir(cfg), progress=_progress(args))
    print(f"done: {run_dir}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from rivc.learn.config import resolve
    from rivc.learn.run import (
        check_extras,
        default_run_dir,
        load_config,
        prepare_run_dir,
        resume,
        train,
    )
    from rivc.learn.server import NetworkCollector, ServeOptions
    from rivc.runtime.collector import task_spaces

    progress = _progress(args)
    options = ServeOptions(**given(args, ServeOptions))
    cfg, over = _config(args)
    if cfg is None:
        cfg = load_config(args.resume)
        run_dir = None
    else:
        cfg = resolve(cfg)
        check_extras(cfg)
        run_dir = prepare_run_dir(args.out or default_run_dir(cfg))  # checked before binding
    collector = NetworkCollector(env_id=cfg.env, horizon=cfg.horizon,
                                 spaces=task_spaces(cfg.task), options=options, log=progress)
    try:
        progress(f"learner listening on {collector.endpoint}; waiting for {options.edges} "
                 "edge(s)")
        collector.wait_for_edges(options.edges)
    except BaseException:
        collector.close()
        raise
    if run_dir is None:
        run_dir = resume(args.resume, iterations=over.get("iterations"), progress=progress,
                         collector=collector)
    else:
        run_dir = train(cfg, run_dir, progress=progress, collector=collector)
    print(f"done: {run_dir}")
    return 0


def _cmd_edge(args: argparse.Namespace) -> int:
    from rivc.runtime.backends import get_runtime
    from rivc.runtime.edge import LIMITS_NOT_OPTIONS, Edge, EdgeError, EdgeOptions, RuntimeLimits

    task = TaskConfig(**given(args, TaskConfig))
    options = EdgeOptions(**given(args, EdgeOptions))
    limits = RuntimeLimits(**given(args, RuntimeLimits, skip=LIMITS_NOT_OPTIONS))
    backend = get_runtime(limits.runtime)
    backend.require(purpose=f"rivc edge --runtime {backend.name}")
    if backend.configure is not None:
        backend.configure({"compile": options.compile})
    edge = Edge(task=task, options=options, limits=limits, log=lambda s: print(s, flush=True),
                learner_horizon="horizon" not in given(args, TaskConfig))
    try:
        n = edge.run()
    except TimeoutError as e:
        print(f"rivc edge: {e}; stopping after {edge.episodes_done} episodes", flush=True)
        return 0
    except EdgeError as e:
        print(f"rivc edge: error: {e}", file=sys.stderr, flush=True)
        return 1
    finally:
        edge.close()
    print(f"edge {edge.edge_id}: {n} episodes" + (", the learner's run is over"
                                                    if edge.finished else ""))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from rivc.learn.evaluate import evaluate

    res = evaluate(args.run_dir, episodes=args.episodes, seed=args.seed, greedy=args.greedy,
                   envs=args.envs, progress=lambda s: print(s, file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(res))
        return 0
    for name in ("snn", "qnn"):
        if name not in res:
            continue
        r = res[name]
        print(f"{name.upper()} policy: reward {r['mean']:.1f} ± {r['std']:.1f} over "
              f"{len(r['returns'])} episodes: {' '.join(f'{x:.0f}' for x in r['returns'])}")
    if res["agreement"] is not None:
        print(f"agreement (argmax QNN == SNN on {res['states']} SNN states): "
              f"{res['agreement']:.3f}")
    for name, r in res.get("reference", {}).items():
        print(f"reference, {name} policy: reward {r['mean']:.1f} ± {r['std']:.1f}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from rivc.render import render

    out = args.out or Path(args.run_dir) / "episode.gif"
    res = render(args.run_dir, out, seed=args.seed, greedy=args.greedy, plot=args.plot,
                 fps=args.fps)
    print(f"{res['steps']} steps, return {res['return']:.1f}: {res['gif']}"
          + (f", {res['plot']}" if res["plot"] else ""))
    return 0


def _cmd_keys(args: argparse.Namespace) -> int:
    from rivc.keys import create_keys

    d = args.dir
    for secret in create_keys(d, args.edges, force=args.force):
        print(f"edge {secret.name.split('.key')[0]}: give it {secret} and {d / 'server.key'}")
    print(f"learner: rivc serve --keys {d}  (accepts the public keys in {d / 'edges'})")
    return 0


def _cmd_robot(args: argparse.Namespace) -> int:
    from rivc.envs.robot.bench import run

    return run(args)


def _build_deploy(p: argparse.ArgumentParser) -> None:
    from rivc.deploy.commands import add_arguments

    add_arguments(p)


def _cmd_deploy(args: argparse.Namespace) -> int:
    from rivc.deploy.commands import run

    return run(args)


def _build_experiment(p: argparse.ArgumentParser) -> None:
    from rivc.experiments.cli import add_arguments

    add_arguments(p)


def _cmd_experiment(args: argparse.Namespace) -> int:
    from rivc.experiments.cli import run

    return run(args)


def _build_robot(sub) -> None:
    from rivc.envs.robot.bench import add_robot_parser

    add_robot_parser(sub)


COMMANDS: dict[str, tuple[str, str, Callable, Callable]] = {
    "train": ("train a policy (default: the cartpole-quick preset)",
              "Run Algorithm 1; every sample is collected by the SNN.", _config_options,
              _cmd_train),
    "eval": ("run a saved SNN (and its QNN) policy for N episodes",
             "Episodes with the run's saved SNN and QNN policies, the rewards of each, and the "
             "argmax agreement on the SNN's states.", _build_eval, _cmd_eval),
    "render": ("play one episode of a saved SNN policy into a GIF",
               "One episode of the run's SNN policy as an animated GIF (camera frame, ball, "
               "reward per step) and a plot of the target and camera trajectories (PanTilt: "
               "the paper's Fig. 12).", _build_render, _cmd_render),
    "serve": ("the learner, serving edges over the network (ZeroMQ)",
              "Algorithm 1 with the samples collected by `rivc edge` processes. Options as for "
              "`rivc train`.", _build_serve, _cmd_serve),
    "edge": ("an edge: an environment and an SNN runtime",
             "Connects to `rivc serve`, runs the episodes it is assigned with the policy it is "
             "sent, sends the samples.", _build_edge, _cmd_edge),
    "keys": ("generate CURVE key pairs for a learner and its edges",
             "Key pairs written like ssh's: secrets 0600, folders 0700 (docs/network.md).",
             _build_keys, _cmd_keys),
    "compare": ("the methods experiment: `rivc experiment methods` (the same options)",
                "The paper's method comparison (Fig. 8), another name of `rivc experiment "
                "methods`: every method on each task over several seeds, then report.md with "
                "the paper's claims and the figures (docs/reproduction.md).", _build_compare,
                _cmd_experiment),
    "experiment": ("the paper's experiments: grids of runs over seeds, statistics, a report",
                   "methods (Fig. 8), bits (Fig. 9), agreement (Fig. 10), robot (Fig. 11-12), "
                   "all; report: report.md with every claim of the paper, our number with its "
                   "95% interval and a verdict, and the figures (docs/reproduction.md).",
                   _build_experiment, _cmd_experiment),
    "deploy": ("take a run to a neurochip: fit check, Akida / NIR / ONNX export, hardware report",
               "check: does θq map onto the chip, layer by layer; akida: the Akida model "
               "(.fbz); nir: θs as a NIR graph; onnx: the FPNN/QNN for a CPU; report: latency, "
               "operations and energy per action of every target (docs/deploy.md).",
               _build_deploy, _cmd_deploy),
    "robot": ("bench commands for the real pan/tilt robot (docs/robot.md)", "", None, _cmd_robot),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the options of ``command`` only (all commands are listed)."""
    parser = Parser(
        prog="rivc", description="Robust Iterative Value Conversion: train SNN policies by deep "
                                 "RL, collect their samples on edges, deploy them to chips.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_, desc, build, _) in COMMANDS.items():
        if name == "robot" and command == "robot":
            _build_robot(sub)
            continue
        p = sub.add_parser(name, help=help_, description=desc or help_)
        if name == command and build is not None:
            build(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    run = COMMANDS[args.command][3]
    try:
        return run(args)
    except Exception as e:
        if not _disk_full(e):
            return _report_error(args, e)
        print(f"rivc {args.command}: error: the disk is full or a file size limit was reached "
              f"({one_line(e, 200)}); free space, then continue with `rivc train --resume "
              "RUN_DIR` (the run is kept as of its last complete iteration)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; continue with `rivc train --resume RUN_DIR`", file=sys.stderr)
        return 130


DISK_FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
DISK_FULL_TEXT = ("No space left on device", "File too large", "Disk quota exceeded")


def _disk_full(e: BaseException) -> bool:
    """An error of a full disk or file size limit, whatever library raised it (safetensors
    reports one as text)."""
    return (isinstance(e, OSError) and e.errno in DISK_FULL) or \
        any(t in str(e) for t in DISK_FULL_TEXT)


def _report_error(args: argparse.Namespace, e: Exception) -> int:
    """One line on stderr: exit status 2 for bad input, 1 for another library's error (zmq,
    safetensors, a driver, ...; :data:`TRACEBACK_ENV` shows its traceback instead)."""
    if isinstance(e, ValueError | OSError | MissingExtra):
        print(f"rivc {args.command}: error: {one_line(e)}", file=sys.stderr)
        return 2
    if os.environ.get(TRACEBACK_ENV):
        raise e
    print(f"rivc {args.command}: error: {type(e).__name__}: {one_line(e)} (set "
          f"{TRACEBACK_ENV}=1 for the traceback)", file=sys.stderr)
    return 1


TRACEBACK_ENV = "RIVC_TRACEBACK"
"""Set to show the traceback of an error the CLI otherwise reports in one line."""


def one_line(e: BaseException, limit: int = 500) -> str:
    """An error's message on one line, at most ``limit`` characters (an OSError's file name
    included)."""
    text = " ".join(str(e).split()) or type(e).__name__
    return text if len(text) <= limit else text[: limit - 1] + "…"


if __name__ == "__main__":
    raise SystemExit(main())
