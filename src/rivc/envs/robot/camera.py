"""Frames: an OpenCV camera (or video file), an emulated camera, and the ball's detection.

Both sources give BGR frames of the configured size; :func:`observe` turns one into the
84×84 grey observation frame (``cv2.cvtColor`` to grey, ``cv2.resize`` with area
interpolation) and finds the ball by its colour (:func:`find_ball`: an HSV range, the centroid
of the pixels inside it, in the observation's pixel coordinates).

``camera.source = "emulator"`` renders the frame with ``PanTilt-v0``'s own renderer from the
servo angles the environment has just read over the bus (the camera pose from the agent's
servos, the ball's direction from the target's), coloured ``camera.ball_bgr`` on black: the
picture the simulated camera would see, so tests and dry runs go through the same detection.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from rivc.envs.pan_tilt import PanTiltEnv
from rivc.envs.robot import require
from rivc.envs.robot.config import BallConfig, CameraConfig


class CameraError(RuntimeError):
    """The camera cannot be opened or gives no frame."""


class OpenCVCamera:
    """``cv2.VideoCapture(device)``: a camera index, a video file or a stream URL.

    A file that ends is rewound when ``loop`` is set, else :meth:`read` raises. The capture is
    asked for ``width × height`` and a one-frame buffer (so a frame is not seconds old);
    frames of another size are resized to it.
    """

    def __init__(self, *, cfg: CameraConfig) -> None:
        cv2 = require("cv2")
        self.cv2, self.cfg = cv2, cfg
        device = cfg.device
        if isinstance(device, str) and not device.isdigit() and "://" not in device \
                and not Path(device).exists():
            raise CameraError(f"camera.device {device!r}: no such file")
        self.cap = cv2.VideoCapture(int(device) if str(device).isdigit() else device)
        if not self.cap.isOpened():
            raise CameraError(f"camera.device {device!r} cannot be opened by OpenCV")
        self.is_file = isinstance(device, str) and Path(device).exists()
        if not self.is_file:
            self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
            self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
            self.cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)

    def read(self, positions_deg: dict[str, float] | None = None) -> np.ndarray:
        """The next BGR frame, ``[height, width, 3]`` uint8 (``positions_deg`` is unused)."""
        ok, frame = self.cap.read()
        if not ok and self.is_file and self.cfg.loop:
            self.cap.set(self.cv2.CAP_PROP_POS_FRAMES, 0)
            ok, frame = self.cap.read()
        if not ok or frame is None:
            raise CameraError(f"camera.device {self.cfg.device!r} gave no frame"
                              + (" (end of the file; set camera.loop = true to rewind)"
                                 if self.is_file else ""))
        if frame.ndim == 2:
            frame = self.cv2.cvtColor(frame, self.cv2.COLOR_GRAY2BGR)
        if frame.shape[:2] != (self.cfg.height, self.cfg.width):
            frame = self.cv2.resize(frame, (self.cfg.width, self.cfg.height),
                                    interpolation=self.cv2.INTER_AREA)
        return frame

    def close(self) -> None:
        self.cap.release()


class _Scene(PanTiltEnv):
    """PanTilt-v0's renderer with the ball where the target servos point."""

    ball = (0.0, 0.0)

    def ball_angles(self, t: int) -> tuple[float, float]:
        return self.ball


class EmulatorCamera:
    """The emulated camera (``camera.source = "emulator"``); see the module docstring."""

    def __init__(self, *, cfg: CameraConfig) -> None:
        if cfg.width != cfg.height:
            raise CameraError(f"the emulated camera is square: camera.width ({cfg.width}) "
                              f"must equal camera.height ({cfg.height})")
        self.cfg = cfg
        self.scene = _Scene(image_size=cfg.width, fov=cfg.fov_deg,
                            ball_radius=cfg.ball_radius_deg, pan_limits=(-89.0, 89.0),
                            tilt_limits=(-89.0, 89.0))
        self.colour = np.asarray(cfg.ball_bgr, dtype=np.float32) / 255.0

    def read(self, positions_deg: dict[str, float] | None = None) -> np.ndarray:
        """The BGR frame the camera at ``positions_deg`` (``{"agent pan": …, …}``) sees."""
        p = positions_deg or {}
        self.scene.pan, self.scene.tilt = p.get("agent pan", 0.0), p.get("agent tilt", 0.0)
        self.scene.ball = (p.get("target pan", 0.0), p.get("target tilt", 0.0))
        grey = self.scene.frame().astype(np.float32)
        return np.rint(grey[..., None] * self.colour).astype(np.uint8)

    def close(self) -> None:
        pass


def open_camera(cfg: CameraConfig):
    """The camera ``cfg.source`` names."""
    return EmulatorCamera(cfg=cfg) if cfg.source == "emulator" else OpenCVCamera(cfg=cfg)


def find_ball(frame_bgr: np.ndarray, ball: BallConfig) -> tuple[tuple[float, float] | None, int]:
    """``((u, v), area)``: the centroid of the pixels inside the HSV range, in the frame's
    pixel coordinates (pixel centres at half-integers), or ``(None, area)`` when fewer than
    ``ball.min_area_px`` pixels match."""
    cv2 = require("cv2")
    hsv = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(ball.hsv_low, np.uint8), np.array(ball.hsv_high, np.uint8))
    m = cv2.moments(mask, binaryImage=True)
    area = int(m["m00"])
    if area < ball.min_area_px:
        return None, area
    return (m["m10"] / m["m00"] + 0.5, m["m01"] / m["m00"] + 0.5), area


def observe(frame_bgr: np.ndarray, ball: BallConfig, size: int = 84) -> dict:
    """One frame → ``{"frame": [size, size] uint8 grey, "ball_px": (u, v) in the size×size
    image or None, "distance_px": min(distance from the image centre, max_distance) —
    max_distance when the ball is not found, "area": matching pixels}``."""
    cv2 = require("cv2")
    grey = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY)
    small = cv2.resize(grey, (size, size), interpolation=cv2.INTER_AREA)
    px, area = find_ball(frame_bgr, ball)
    h, w = frame_bgr.shape[:2]
    if px is None:
        return {"frame": small, "ball_px": None, "distance_px": ball.max_distance, "area": area}
    u, v = px[0] * size / w, px[1] * size / h
    d = min(math.hypot(u - size / 2, v - size / 2), ball.max_distance)
    return {"frame": small, "ball_px": (u, v), "distance_px": d, "area": area}
