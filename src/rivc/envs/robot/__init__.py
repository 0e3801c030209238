"""``PanTiltRobot-v0``: the paper's real robot (§5.3) as a gymnasium environment on the edge.

Two Dynamixel XM430-W350-T servos carry the camera (the agent's pan and tilt), two more carry
the ball (the target's pan and tilt); all four are driven through the official
``dynamixel-sdk`` (protocol 2.0), the camera through OpenCV. The observation space, action
space and horizon are those of ``PanTilt-v0``. See ``docs/robot.md``.

Modules: :mod:`~rivc.envs.robot.config` (the TOML robot config),
:mod:`~rivc.envs.robot.servos` (the servo bus), :mod:`~rivc.envs.robot.camera`
(frames and ball detection), :mod:`~rivc.envs.robot.env` (the environment),
:mod:`~rivc.envs.robot.emulator` (a protocol 2.0 servo emulator on a pseudo-terminal) and
:mod:`~rivc.envs.robot.bench` (``rivc robot check`` / ``calibrate``).

Nothing here imports ``dynamixel_sdk`` or ``cv2`` at import time; a missing extra raises
:class:`MissingExtra` with the one line that installs it.
"""

from __future__ import annotations

INSTALL_HINT = 'pip install "rivc[robot]"'


class MissingExtra(ImportError):
    """The robot extra (dynamixel-sdk, opencv-python-headless, pyserial) is not installed."""


def require(module: str):
    """``import module`` or raise :class:`MissingExtra` naming the one command that fixes it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingExtra(f"the robot needs {module!r} ({e}); install it with: "
                           f"{INSTALL_HINT}") from None


__all__ = ["INSTALL_HINT", "MissingExtra", "require"]
