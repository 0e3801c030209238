"""A short training run on the emulated robot over the network (docs/robot.md).

Starts the Dynamixel emulator on a pseudo-terminal, writes a robot config for it (emulated
camera, 84×84, control period ``--period``), then a real ``rivc serve`` learner and a real
``rivc edge --env PanTiltRobot-v0`` on loopback, and prints the learner's per-iteration lines::

    python scripts/robot_emulated_run.py --iterations 5 --out runs/robot-emulated
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
from pathlib import Path

from rivc.envs.robot.emulator import ServoEmulator

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "robot.example.toml"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--period", type=float, default=0.02, help="control period, s")
    ap.add_argument("--out", type=Path, default=Path("runs/robot-emulated"))
    args = ap.parse_args()
    with ServoEmulator(ids=(1, 2, 3, 4)) as emu:
        cfg = args.out.with_suffix(".toml")
        cfg.parent.mkdir(parents=True, exist_ok=True)
        text = EXAMPLE.read_text().replace('"/dev/ttyUSB0"', f'"{emu.port}"')
        for old, new in {'source = "opencv"': 'source = "emulator"', "width = 640": "width = 84",
                         "height = 480": "height = 84",
                         "period_s = 0.2": f"period_s = {args.period}"}.items():
            text = text.replace(old, new)
        cfg.write_text(text)
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        robot = ["--env", "PanTiltRobot-v0", "--env-options", f"config={cfg}"]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        cli = [sys.executable, "-m", "rivc.cli"]
        serve = subprocess.Popen([*cli, "serve", "--bind", f"tcp://127.0.0.1:{port}",
                                  "--edges", "1", "--preset", "pan-tilt-quick", *robot,
                                  "--iterations", str(args.iterations), "--out", str(args.out)],
                                 env=env)
        edge = subprocess.Popen([*cli, "edge", "--connect", f"tcp://127.0.0.1:{port}", *robot,
                                 "--horizon", "30", "--edge-id", "robot", "--give-up", "30"],
                                stdout=subprocess.DEVNULL, env=env)
        status = serve.wait()
        edge.wait(timeout=120)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
