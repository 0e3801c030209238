"""Draw the pictures of docs/tasks.md: python scripts/task_figures.py [--out docs]."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from rivc.envs.pan_tilt import RANDOM_POINTS, PanTiltEnv  # noqa: E402
from rivc.envs.visual_servo import VisualServoEnv  # noqa: E402


def visual_servo(out: Path) -> None:
    env = VisualServoEnv(render_mode="rgb_array")
    obs, _ = env.reset()
    for _ in range(6):
        obs, *_ = env.step(5)  # +2 px a step
    fig = plt.figure(figsize=(9, 4.6))
    ax = fig.add_axes([0.05, 0.5, 0.9, 0.44])
    ax.imshow(env.render_strip(), interpolation="nearest")
    ts = np.arange(51)
    ax.plot([env.ball_x(t) for t in ts], 42 + 0 * ts, "y.", ms=2)
    ax.set_title(f"field {env.field_width}×{env.frame_size} px, ball radius {env.ball_radius:g} "
                 f"px, x_ball(t) = {env.field_width // 2} + {env.ball_amplitude:g}·sin(2πt/"
                 f"{env.ball_period:g}) (dots: t = 0..50); camera window (red) at t = 6",
                 fontsize=8)
    for i in range(3):
        a = fig.add_axes([0.08 + 0.3 * i, 0.04, 0.25, 0.38])
        a.imshow(obs[i], cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        a.set_title(f"observation[{i}] (t = {4 + i})", fontsize=8)
        a.axis("off")
    fig.savefig(out / "visual-servo.png", dpi=110)
    plt.close(fig)


def pan_tilt(out: Path) -> None:
    fig, axes = plt.subplots(1, 4, figsize=(11, 3))
    env = PanTiltEnv()
    t = np.arange(0, 10.01, 0.05)
    axes[0].plot(25 * np.sin(math.pi / 5 * t), 15 * np.sin(2 * math.pi / 5 * t), "k-", lw=1)
    k = np.arange(31)
    axes[0].plot(25 * np.sin(math.pi / 5 * 0.2 * k), 15 * np.sin(2 * math.pi / 5 * 0.2 * k),
                 "C0o", ms=3, label="T = 30 steps of 0.2 s")
    axes[0].plot(*zip(*RANDOM_POINTS), "rs", ms=4, label="random: 9 points")
    axes[0].set_xlabel("φ1 (°)")
    axes[0].set_ylabel("φ2 (°)")
    axes[0].set_title("ball trajectories", fontsize=9)
    axes[0].legend(fontsize=6, loc="lower right")
    axes[0].set_aspect("equal")
    env.reset(seed=0)
    for _ in range(4):
        env.step(8)
    axes[1].imshow(env.frame(), cmap="gray", vmin=0, vmax=255)
    axes[1].set_title(f"camera at (0°, 0°), t = {env.t}", fontsize=9)
    nuis = PanTiltEnv(clutter=12, lighting=0.3, noise=6.0)
    nuis.reset(seed=1)
    for _ in range(4):
        nuis.step(8)
    axes[2].imshow(nuis.frame(), cmap="gray", vmin=0, vmax=255)
    axes[2].set_title("clutter=12, lighting=0.3, noise=6", fontsize=9)
    env.reset(seed=0)
    for _ in range(4):
        env.step(2)  # pan +4° a step
    axes[3].imshow(env.frame(), cmap="gray", vmin=0, vmax=255)
    axes[3].set_title(f"after 4 × E: pan {env.pan:g}°", fontsize=9)
    for a in axes[1:]:
        a.axis("off")
    fig.tight_layout()
    fig.savefig(out / "pan-tilt.png", dpi=110)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("docs"))
    args = p.parse_args()
    visual_servo(args.out)
    pan_tilt(args.out)
    print(f"wrote {args.out / 'visual-servo.png'} and {args.out / 'pan-tilt.png'}")


if __name__ == "__main__":
    main()
