"""The ``rivc`` command: ``rivc train`` and ``rivc eval``.

``rivc train`` options are generated from :class:`rivc.config.TrainConfig`, so ``--help`` and
the config cannot disagree. A value given on the command line overrides the preset's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import types
import typing
from dataclasses import fields
from pathlib import Path

from rivc.algos.rstdp import RSTDPConfig
from rivc.config import PRESETS, TrainConfig, preset

_SKIP = {"preset", "rstdp"}


def _field_type(f) -> tuple[type, bool]:
    """(element type, is a tuple) of a config field, unwrapping ``X | None``."""
    hints = typing.get_type_hints(TrainConfig)
    t = hints[f.name]
    if isinstance(t, types.UnionType) or typing.get_origin(t) is typing.Union:
        t = next(a for a in typing.get_args(t) if a is not type(None))
    if typing.get_origin(t) is tuple:
        return typing.get_args(t)[0], True
    return t, False


def _add_config_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("config (override the preset; defaults shown are cartpole-quick's)")
    base = preset("cartpole-quick")
    for f in fields(TrainConfig):
        if f.name in _SKIP:
            continue
        typ, many = _field_type(f)
        default = getattr(base, f.name)
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        g.add_argument(
            f"--{f.name.replace('_', '-')}",
            dest=f.name,
            type=typ,
            nargs="+" if many else None,
            default=None,
            metavar=f.name.upper(),
            help=f"{f.metadata['help']} [default: {shown}]",
        )


def _add_rstdp_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("R-STDP (method r-stdp)")
    for f in fields(RSTDPConfig):
        g.add_argument(f"--rstdp-{f.name.replace('_', '-')}", dest=f"rstdp__{f.name}",
                       type=type(f.default), default=None, metavar=f.name.upper(),
                       help=f"{f.metadata['help']} [default: {f.default}]")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rivc",
        description="Robust Iterative Value Conversion: train SNN policies by deep RL.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    t = sub.add_parser("train", help="train a policy (default: the cartpole-quick preset)",
                       description="Run Algorithm 1; every sample is collected by the SNN.")
    t.add_argument("--preset", default="cartpole-quick",
                   help=f"starting values, one of {sorted(PRESETS)} [default: cartpole-quick]")
    t.add_argument("--out", type=Path, default=None,
                   help="run directory to create [default: runs/<env>__<method>__<seed>__<time>]")
    t.add_argument("--resume", type=Path, default=None, metavar="DIR",
                   help="continue the run in DIR from its last completed iteration "
                        "(only --iterations may be changed)")
    t.add_argument("--quiet", action="store_true", help="no progress lines")
    _add_config_options(t)
    _add_rstdp_options(t)

    e = sub.add_parser("eval", help="run a saved SNN (and its QNN) policy for N episodes",
                       description="Episodes with the run's saved SNN and QNN policies, the "
                                   "rewards of each, and the argmax agreement on the SNN's "
                                   "states.")
    e.add_argument("run_dir", type=Path, help="a run directory written by `rivc train`")
    e.add_argument("--episodes", type=int, default=10, help="episodes per policy [default: 10]")
    e.add_argument("--seed", type=int, default=12345, help="seed of the episodes [default: 12345]")
    e.add_argument("--greedy", action="store_true",
                   help="take argmax actions instead of sampling softmax(β·P)")
    e.add_argument("--json", action="store_true", help="print the result as one JSON object")

    r = sub.add_parser("render", help="play one episode of a saved SNN policy into a GIF",
                       description="One episode of the run's SNN policy as an animated GIF "
                                   "(camera frame, ball, reward per step) and a plot of the "
                                   "target and camera trajectories (PanTilt: the paper's "
                                   "Fig. 12).")
    r.add_argument("run_dir", type=Path, help="a run directory written by `rivc train`")
    r.add_argument("--out", type=Path, default=None,
                   help="GIF to write [default: RUN_DIR/episode.gif]")
    r.add_argument("--plot", type=Path, default=None,
                   help="trajectory plot [default: OUT with _trajectory.png]")
    r.add_argument("--seed", type=int, default=0, help="episode seed [default: 0]")
    r.add_argument("--greedy", action="store_true",
                   help="take argmax actions instead of sampling softmax(β·P)")
    r.add_argument("--fps", type=float, default=8.0, help="GIF frames per second [default: 8]")

    sv = sub.add_parser("serve", help="the learner, serving edges over the network (ZeroMQ)",
                        description="Algorithm 1 with the samples collected by `rivc edge` "
                                    "processes. Options as for `rivc train`.")
    sv.add_argument("--bind", default="tcp://127.0.0.1:5555",
                    help="ZeroMQ endpoint to listen on [default: tcp://127.0.0.1:5555]; "
                         "anything but loopback needs --keys")
    sv.add_argument("--keys", type=Path, default=None, metavar="DIR",
                    help="CURVE keys made by `rivc keys DIR`: only edges listed in DIR/edges "
                         "may connect, and all traffic is encrypted")
    sv.add_argument("--edges", type=int, default=1, help="edges to wait for before the first "
                                                          "iteration [default: 1]")
    sv.add_argument("--episode-timeout", type=float, default=30.0, metavar="S",
                    help="reassign an episode not back after S seconds [default: 30]")
    sv.add_argument("--keep-stale", action="store_true",
                    help="keep samples of older policy versions (default: count and drop)")
    sv.add_argument("--max-transitions", type=int, default=100_000,
                    help="largest sample batch accepted [default: 100000]")
    sv.add_argument("--preset", default="cartpole-quick")
    sv.add_argument("--out", type=Path, default=None)
    sv.add_argument("--resume", type=Path, default=None, metavar="DIR")
    sv.add_argument("--quiet", action="store_true")
    _add_config_options(sv)

    ed = sub.add_parser("edge", help="an edge: an environment and an SNN runtime",
                        description="Connects to `rivc serve`, runs the episodes it is "
                                    "assigned with the policy it is sent, sends the samples.")
    ed.add_argument("--connect", default="tcp://127.0.0.1:5555")
    ed.add_argument("--env", default="CartPole-v1", help="gymnasium id [default: CartPole-v1]")
    ed.add_argument("--horizon", type=int, default=100, help="T [default: 100]")
    ed.add_argument("--env-options", nargs="+", default=(), metavar="KEY=VALUE",
                    help="constructor arguments of the environment (docs/tasks.md)")
    ed.add_argument("--edge-id", default=None, help="a stable name [default: random]")
    ed.add_argument("--key", type=Path, default=None, help="this edge's .key_secret file")
    ed.add_argument("--server-key", type=Path, default=None, help="the learner's server.key")
    ed.add_argument("--timeout", type=float, default=10.0, metavar="S",
                    help="seconds to wait for a reply before reconnecting [default: 10]")
    ed.add_argument("--give-up", type=float, default=600.0, metavar="S",
                    help="exit after S seconds without a learner [default: 600]")
    ed.add_argument("--max-episodes", type=int, default=None)

    k = sub.add_parser("keys", help="generate CURVE key pairs for a learner and its edges")
    k.add_argument("dir", type=Path, help="folder to write (server.key, server.key_secret, "
                                          "edges/<name>.key, <name>.key_secret)")
    k.add_argument("--edges", nargs="+", default=["edge0"], metavar="NAME",
                   help="edge names [default: edge0]")

    c = sub.add_parser("compare", help="every method on one preset over several seeds",
                       description="The paper's method comparison: runs each (method, seed) "
                                   "into OUT/<method>__<seed>, reusing or resuming runs already "
                                   "there, then writes summary.md, summary.json and "
                                   "comparison.png.")
    c.add_argument("--preset", default="cartpole-quick", help="[default: cartpole-quick]")
    c.add_argument("--methods", nargs="+", default=None, metavar="METHOD",
                   help="methods to compare [default: all]")
    c.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="[default: 0 1 2]")
    c.add_argument("--iterations", type=int, default=None, help="override the preset's I")
    c.add_argument("--out", type=Path, default=None,
                   help="folder of the runs [default: runs/compare__<preset>]")
    return parser


def _overrides(args: argparse.Namespace) -> dict:
    out = {}
    for f in fields(TrainConfig):
        v = getattr(args, f.name, None)
        if f.name not in _SKIP and v is not None:
            out[f.name] = tuple(v) if isinstance(v, list) else v
    rstdp = {f.name: getattr(args, f"rstdp__{f.name}") for f in fields(RSTDPConfig)
             if getattr(args, f"rstdp__{f.name}", None) is not None}
    if rstdp:
        out["rstdp"] = dataclasses.replace(RSTDPConfig(), **rstdp)
    return out


def _cmd_train(args: argparse.Namespace) -> int:
    from rivc.run import default_run_dir, resume, train

    progress = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    over = _overrides(args)
    if args.resume is not None:
        extra = sorted(set(over) - {"iterations"})
        if extra or args.out is not None:
            raise ValueError(f"--resume continues a run with its own config; cannot also set "
                             f"{extra or ['--out']} (only --iterations)")
        run_dir = resume(args.resume, iterations=over.get("iterations"), progress=progress)
    else:
        cfg = preset(args.preset, **over)
        run_dir = train(cfg, args.out or default_run_dir(cfg), progress=progress)
    print(f"done: {run_dir}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from rivc.render import render

    if not args.fps > 0:
        raise ValueError(f"--fps must be > 0, got {args.fps}")
    out = args.out or Path(args.run_dir) / "episode.gif"
    res = render(args.run_dir, out, seed=args.seed, greedy=args.greedy, plot=args.plot,
                 fps=args.fps)
    print(f"{res['steps']} steps, return {res['return']:.1f}: {res['gif']}"
          + (f", {res['plot']}" if res["plot"] else ""))
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from rivc.evaluate import evaluate

    if args.episodes < 1:
        raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
    res = evaluate(args.run_dir, episodes=args.episodes, seed=args.seed, greedy=args.greedy)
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


def _cmd_compare(args: argparse.Namespace) -> int:
    from rivc.experiments.compare import default_methods, run_all

    methods = args.methods or default_methods()
    over = {} if args.iterations is None else {"iterations": args.iterations}
    run_all(preset_name=args.preset, methods=methods, seeds=args.seeds,
            out=args.out or Path("runs") / f"compare__{args.preset}", overrides=over,
            progress=lambda s: print(s, flush=True))
    out = args.out or Path("runs") / f"compare__{args.preset}"
    print((out / "summary.md").read_text())
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from rivc.edge.learner import NetworkCollector
    from rivc.run import default_run_dir, load_config, resume, train

    progress = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    over = _overrides(args)
    cfg = load_config(args.resume) if args.resume else preset(args.preset, **over)
    collector = NetworkCollector(bind=args.bind, env_id=cfg.env, horizon=cfg.horizon,
                                 keys_dir=args.keys, max_transitions=args.max_transitions,
                                 episode_timeout_s=args.episode_timeout,
                                 keep_stale=args.keep_stale, log=progress)
    progress(f"learner listening on {collector.endpoint}; waiting for {args.edges} edge(s)")
    collector.wait_for_edges(args.edges)
    if args.resume:
        run_dir = resume(args.resume, iterations=over.get("iterations"), progress=progress,
                         collector=collector)
    else:
        run_dir = train(cfg, args.out or default_run_dir(cfg), progress=progress,
                        collector=collector)
    print(f"done: {run_dir}")
    return 0


def _cmd_edge(args: argparse.Namespace) -> int:
    from rivc.edge.client import Edge

    edge = Edge(connect=args.connect, env_id=args.env, horizon=args.horizon,
                edge_id=args.edge_id, secret_key=args.key, server_key=args.server_key,
                timeout_s=args.timeout, log=lambda s: print(s, flush=True),
                env_options=args.env_options)
    try:
        n = edge.run(max_episodes=args.max_episodes, reconnect_s=args.give_up)
    except TimeoutError as e:
        print(f"rivc edge: {e}; stopping after {edge.episodes_done} episodes", flush=True)
        return 0
    finally:
        edge.close()
    print(f"edge {edge.edge_id}: {n} episodes")
    return 0


def _cmd_keys(args: argparse.Namespace) -> int:
    import shutil

    import zmq.auth

    d = args.dir
    (d / "edges").mkdir(parents=True, exist_ok=True)
    zmq.auth.create_certificates(str(d), "server")
    for name in args.edges:
        public, secret = zmq.auth.create_certificates(str(d), name)
        shutil.move(public, d / "edges" / f"{name}.key")
        print(f"edge {name}: give it {secret} and {d / 'server.key'}")
    print(f"learner: rivc serve --keys {d}  (accepts the public keys in {d / 'edges'})")
    return 0


_COMMANDS = {"train": _cmd_train, "eval": _cmd_eval, "render": _cmd_render,
             "compare": _cmd_compare,
             "serve": _cmd_serve, "edge": _cmd_edge, "keys": _cmd_keys}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return _COMMANDS[args.command](args)
    except ValueError as e:
        print(f"rivc {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; continue with `rivc train --resume RUN_DIR`", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
