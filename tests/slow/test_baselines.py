"""Slow tier for the baselines (docs/presets.md, issue notes for the measured runs)."""

import numpy as np
import pytest

from rivc.learn.config import preset
from rivc.learn.run import read_metrics, train

pytestmark = pytest.mark.slow

RANDOM_POLICY_REWARD = 22.9
"""Mean total reward of uniformly random actions on CartPole-v1 capped at T = 100
(500 episodes; std 11.7)."""


def test_rstdp_improves_on_a_random_policy(tmp_path):
    # measured (seeds 0, 1, 2): mean reward of the last 5 iterations 34, 47, 45
    run = train(preset("cartpole-quick", method="r-stdp", seed=0, threads=1), tmp_path / "r",
                progress=print)
    last5 = np.mean([r["reward_mean"] for r in read_metrics(run)[-5:]])
    assert last5 >= RANDOM_POLICY_REWARD + 5, last5


def test_fpnn_cvi_learns(tmp_path):
    # measured (`rivc compare --methods fpnn-cvi --seeds 0 1 2`, 25 iterations): rewards reach
    # 100 at iteration 10, 10 and 9 and end at 100, 97, 100. Twelve iterations here: the mean
    # of the last three must be far above random (22.9) and near the top.
    run = train(preset("cartpole-quick", method="fpnn-cvi", seed=0, threads=1,
                       iterations=12), tmp_path / "f", progress=print)
    rows = read_metrics(run)
    last3 = np.mean([r["reward_mean"] for r in rows[-3:]])
    assert rows[0]["reward_mean"] < 50
    assert last3 >= 80, [round(r["reward_mean"]) for r in rows]
