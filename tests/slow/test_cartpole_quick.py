"""The cartpole-quick preset learns: within its iterations, the SNN policy's mean total reward
over an iteration's episodes reaches 90 of 100 (docs/presets.md has the seeds it was tuned on),
looked at after 16 iterations and, if not there yet, after all 25."""

import pytest

from rivc.learn.config import preset
from rivc.learn.run import read_metrics, resume, train

pytestmark = pytest.mark.slow


FIRST_LOOK = 16
"""Iterations trained before the first look: every seed of docs/performance.md's before/after
table reached 100 by iteration 11–21, seed 0 by 12; the run goes on to the preset's I only
when it has not reached 90 by then, so that the claim stays "within the preset's iterations".
The price: a collapse after success (docs/presets.md, step 4) past iteration 16 goes unseen
here; the 5-seed runs of docs/performance.md are where that is measured."""


def test_cartpole_quick_reaches_90(tmp_path):
    # threads=1: the measured run (docs/presets.md); float sums are then the same on any
    # machine, so the trajectory is too.
    cfg = preset("cartpole-quick", seed=0, threads=1)
    run = train(cfg.replace(iterations=FIRST_LOOK), tmp_path / "run", progress=print)
    rows = read_metrics(run)
    if rows[-1]["reward_mean"] < 90:
        rows = read_metrics(resume(run, iterations=cfg.iterations, progress=print))
    assert len(rows) in (FIRST_LOOK, cfg.iterations)
    first, last = rows[0], rows[-1]
    assert first["reward_mean"] < 50  # it starts from a poor policy ...
    assert last["reward_mean"] >= 90, [round(r["reward_mean"]) for r in rows]  # ... and learns
    assert last["agreement"] >= 0.7
