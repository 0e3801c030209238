"""The cartpole-quick preset learns: the SNN policy's mean total reward over the last
iteration's episodes reaches 90 of 100 (docs/presets.md has the seeds it was tuned on)."""

import pytest

from rivc.learn.config import preset
from rivc.learn.run import read_metrics, train

pytestmark = pytest.mark.slow


def test_cartpole_quick_reaches_90(tmp_path):
    # threads=1: the measured run (docs/presets.md); float sums are then the same on any
    # machine, so the trajectory is too.
    run = train(preset("cartpole-quick", seed=0, threads=1), tmp_path / "run", progress=print)
    rows = read_metrics(run)
    assert len(rows) == preset("cartpole-quick").iterations
    first, last = rows[0], rows[-1]
    assert first["reward_mean"] < 50  # it starts from a poor policy ...
    assert last["reward_mean"] >= 90, [round(r["reward_mean"]) for r in rows]  # ... and learns
    assert last["agreement"] >= 0.7
