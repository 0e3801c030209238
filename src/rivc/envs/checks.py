"""Argument checks shared by the image tasks: a clear ``ValueError`` naming the bad value."""

from __future__ import annotations


def check(ok: bool, msg: str) -> None:
    if not ok:
        raise ValueError(msg)


def check_frame_args(*, background: int, ball_intensity: int, frames: int,
                     render_mode: str | None) -> None:
    """Grey levels in 0..255, at least one stacked frame, ``render_mode`` None or rgb_array."""
    for name, v in (("background", background), ("ball_intensity", ball_intensity)):
        check(isinstance(v, int) and 0 <= v <= 255, f"{name} must be in 0..255, got {v!r}")
    check(isinstance(frames, int) and frames >= 1, f"frames must be >= 1, got {frames!r}")
    check(render_mode in (None, "rgb_array"),
          f"render_mode must be None or 'rgb_array', got {render_mode!r}")
