"""Slow tier for the image tasks: a short visual-servo-quick run improves its SNN policy."""

import pytest

from rivc.envs.baselines import reference_returns
from rivc.learn.config import preset
from rivc.learn.run import read_metrics, train

pytestmark = pytest.mark.slow


def test_visual_servo_quick_improves_over_its_first_iteration(tmp_path):
    # measured (seed 0, full 20 iterations, docs/presets.md): −1914 at iteration 1, −1077 at
    # 5, −486 at 10, −265 at 20; random moves −1816, never moving −1892. Eight iterations
    # here: −664 at 8 in a CI run of 2026-12-22 (the thresholds below are −1214 and −1316).
    cfg = preset("visual-servo-quick", seed=0, threads=1, iterations=8)
    rows = read_metrics(train(cfg, tmp_path / "vs", progress=print))
    first, last = rows[0]["reward_mean"], rows[-1]["reward_mean"]
    ref = reference_returns("VisualServo-v0", horizon=cfg.horizon, episodes=20)
    assert last >= first + 700, [round(r["reward_mean"]) for r in rows]
    assert last >= ref["random"]["mean"] + 500 and last >= ref["still"]["mean"] + 500
    assert rows[-1]["agreement"] >= 0.8
