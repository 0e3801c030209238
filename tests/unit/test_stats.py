"""rivc.experiments.stats against values worked out by hand (arithmetic in the comments)."""

import json
import math

import numpy as np
import pytest

pytest.importorskip("scipy")

from scipy import stats as sst  # noqa: E402

from rivc.experiments.stats import (  # noqa: E402
    _mwu_method,
    auc,
    bootstrap_ci,
    compare,
    final_reward,
    iqm,
    iqm_ci,
    pairwise,
    summarize_runs,
)

# Degenerate inputs must give a result, not warnings: any warning fails a test here.
pytestmark = pytest.mark.filterwarnings("error")

FAST = {"n_resamples": 2000}


def run(rewards, agreement=None):
    """One run's metrics rows: reward_mean per iteration, agreement per iteration (or None)."""
    agreement = [None] * len(rewards) if agreement is None else agreement
    return [{"iteration": i, "reward_mean": float(r), "agreement": g}
            for i, (r, g) in enumerate(zip(rewards, agreement))]


# --- per-run numbers ---------------------------------------------------------------------------

ROWS = run([10, 20, 30, 40, 50, 60])


def test_final_reward_by_hand():
    # last 5: (20 + 30 + 40 + 50 + 60) / 5 = 200 / 5 = 40
    assert final_reward(ROWS) == 40.0
    # last 1: the final iteration, 60
    assert final_reward(ROWS, last=1) == 60.0
    # last 2: (50 + 60) / 2 = 55
    assert final_reward(ROWS, last=2) == 55.0
    # more than the run has: all 6, 210 / 6 = 35
    assert final_reward(ROWS, last=10) == 35.0


def test_auc_by_hand():
    # (10 + 20 + 30 + 40 + 50 + 60) / 6 = 210 / 6 = 35
    assert auc(ROWS) == 35.0
    # a run that learns early beats one that learns late at equal final reward:
    # early (0 + 50 + 50) / 3 = 33.33,  late (0 + 0 + 50) / 3 = 16.67
    assert auc(run([0, 50, 50])) == pytest.approx(100 / 3)
    assert auc(run([0, 0, 50])) == pytest.approx(50 / 3)


def test_per_run_errors():
    with pytest.raises(ValueError):
        final_reward([])
    with pytest.raises(ValueError):
        final_reward(ROWS, last=0)
    with pytest.raises(ValueError):
        auc([])


# --- IQM ---------------------------------------------------------------------------------------

def test_iqm_by_hand():
    # n = 8: drop floor(8/4) = 2 at each end → mean(3, 4, 5, 6) = 18 / 4 = 4.5
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8]) == 4.5
    assert iqm([8, 1, 7, 2, 6, 3, 5, 4]) == 4.5  # order does not matter
    # n = 5: drop floor(5/4) = 1 at each end → mean(2, 3, 4) = 3 (middle 60%, not 50%);
    # the outlier 100 does not move it
    assert iqm([1, 2, 3, 4, 100]) == 3.0
    # n = 6: drop 1 at each end → mean(2, 3, 4, 5) = 3.5 (middle 67%)
    assert iqm([1, 2, 3, 4, 5, 60]) == 3.5
    # n = 3: nothing dropped → plain mean (1 + 2 + 9) / 3 = 4
    assert iqm([1, 2, 9]) == 4.0
    assert iqm([7]) == 7.0


def test_iqm_is_the_middle_half_when_n_is_a_multiple_of_4():
    # rliable's IQM, the mean of the middle 50% of the sorted samples
    x = np.random.default_rng(1).normal(size=40)
    middle = np.sort(x)[10:30]
    assert iqm(x) == pytest.approx(middle.mean(), abs=1e-12)


# --- bootstrap intervals -----------------------------------------------------------------------

def test_bootstrap_degenerate_is_a_point():
    # one value, or all equal: every resample is the sample → (v, v, v)
    assert bootstrap_ci([3.0], **FAST) == (3.0, 3.0, 3.0)
    assert bootstrap_ci([2.0, 2.0, 2.0], **FAST) == (2.0, 2.0, 2.0)
    assert iqm_ci([4.0], **FAST) == (4.0, 4.0, 4.0)
    assert iqm_ci([5.0] * 6, **FAST) == (5.0, 5.0, 5.0)


def test_bootstrap_two_values_by_hand():
    # [0, 1]: a resample's mean is 0 (p 1/4), 0.5 (p 1/2) or 1 (p 1/4), so the 2.5% and
    # 97.5% percentiles of the bootstrap distribution are 0 and 1
    assert bootstrap_ci([0.0, 1.0], **FAST) == (0.5, 0.0, 1.0)


def test_bootstrap_contains_the_mean_and_shrinks_with_n():
    # [8, 12] repeated k times: mean 10, σ = 2 whatever n = 2k, so the interval's width
    # ≈ 2·1.96·σ/√n is about 3.2 for n = 6 and about 0.88 for n = 80
    small, large = [8.0, 12.0] * 3, [8.0, 12.0] * 40
    m6, lo6, hi6 = bootstrap_ci(small, **FAST)
    m80, lo80, hi80 = bootstrap_ci(large, **FAST)
    assert m6 == 10.0 and m80 == 10.0
    assert lo6 < m6 < hi6 and lo80 < m80 < hi80
    assert hi6 - lo6 == pytest.approx(3.2, abs=0.6)
    assert hi80 - lo80 == pytest.approx(0.88, abs=0.15)
    assert hi80 - lo80 < (hi6 - lo6) / 2
    # a lower confidence level gives a narrower interval
    _, lo50, hi50 = bootstrap_ci(large, confidence=0.5, **FAST)
    assert lo80 < lo50 < hi50 < hi80


def test_iqm_ci_contains_the_iqm():
    x = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 80.0]
    point, lo, hi = iqm_ci(x, **FAST)
    assert point == 4.5  # mean(3, 4, 5, 6)
    assert lo <= point <= hi
    assert hi < 80.0  # trimmed: the outlier cannot drag the whole interval


def test_bootstrap_is_deterministic_per_seed():
    x = np.random.default_rng(2).normal(size=12)
    assert bootstrap_ci(x, seed=3, **FAST) == bootstrap_ci(x, seed=3, **FAST)
    assert bootstrap_ci(x, seed=3, **FAST) != bootstrap_ci(x, seed=4, **FAST)


def test_bootstrap_rejects_bad_input():
    for bad in ([], [1.0, float("nan")], [float("inf")]):
        with pytest.raises(ValueError):
            bootstrap_ci(bad, **FAST)
    with pytest.raises(ValueError):
        bootstrap_ci([1.0, 2.0], confidence=1.5, **FAST)


# --- tests between methods ---------------------------------------------------------------------

def test_mannwhitney_separated_samples_by_hand():
    # U of a = number of (a_i, b_j) pairs with a_i > b_j = 0. Under H0 all C(6, 3) = 20 ways of
    # labelling the ranks are equally likely; U = 0 in one of them, U = 9 in one:
    # two-sided p = 2 · 1/20 = 0.1
    r = compare([1, 2, 3], [4, 5, 6])
    assert r == {"test": "mannwhitney", "statistic": 0.0, "p_value": pytest.approx(0.1),
                 "n_a": 3, "n_b": 3}
    # the other way round U = 9, same p
    r = compare([4, 5, 6], [1, 2, 3])
    assert (r["statistic"], r["p_value"]) == (9.0, pytest.approx(0.1))


def test_mannwhitney_interleaved_by_hand():
    # a = [1, 3, 5], b = [2, 4, 6]: U = 0 (1) + 1 (3 > 2) + 2 (5 > 2, 4) = 3.
    # Null counts of U = 0..9 for 3 vs 3 (partitions of U into ≤ 3 parts ≤ 3):
    #   1, 1, 2, 3, 3, 3, 3, 2, 1, 1  (sum 20)
    # P(U ≤ 3) = (1 + 1 + 2 + 3) / 20 = 7/20 → two-sided p = 2 · 7/20 = 0.7
    r = compare([1, 3, 5], [2, 4, 6])
    assert r["statistic"] == 3.0
    assert r["p_value"] == pytest.approx(0.7)


def test_mannwhitney_with_ties_is_exact_permutation():
    # a = [1, 2], b = [2, 3]: U = (1 vs 2, 3: 0) + (2 vs 2: ½, 2 vs 3: 0) = 0.5.
    # The 6 ways to pick a's two values from {1, 2, 2', 3}:
    #   {1,2} 0.5, {1,2'} 0.5, {1,3} 2, {2,2'} 2, {2,3} 3.5, {2',3} 3.5   (mean 2)
    # |U − 2| ≥ 1.5 in 4 of 6 → p = 2/3
    r = compare([1, 2], [2, 3])
    assert r["statistic"] == 0.5
    assert r["p_value"] == pytest.approx(2 / 3)
    # a = [1, 1], b = [2, 2]: U over the 6 picks from {1, 1', 2, 2'} is
    #   {1,1'} 0, {2,2'} 4, and 2 for the 4 mixed picks → p = 2 · P(U ≤ 0) = 2/6
    r = compare([1, 1], [2, 2])
    assert (r["statistic"], r["p_value"]) == (0.0, pytest.approx(1 / 3))


def test_mannwhitney_method_choice():
    rng = np.random.default_rng(0)
    assert _mwu_method(np.arange(5.0), np.arange(5.0) + 0.5) == "exact"
    assert _mwu_method(rng.random(100), rng.random(100)) == "exact"  # 100·100 pairs
    assert _mwu_method(rng.random(101), rng.random(100)) == "asymptotic"
    tied = np.array([500.0] * 7 + [100.0])
    assert isinstance(_mwu_method(tied, tied - 1), sst.PermutationMethod)  # C(16, 8) = 12870
    assert _mwu_method(np.r_[tied, 3.0], tied - 1) == "asymptotic"  # C(17, 9) = 24310


def test_welch_by_hand():
    # a = [1, 2, 3]: mean 2, s² = (1 + 0 + 1) / 2 = 1
    # b = [4, 5, 7]: mean 16/3, s² = (16/9 + 1/9 + 25/9) / 2 = 7/3
    # SE² = 1/3 + (7/3)/3 = 10/9 → t = (2 − 16/3) / √(10/9) = (−10/3) / (√10/3) = −√10
    # Welch–Satterthwaite df = (10/9)² / ((1/3)²/2 + (7/9)²/2) = (100/81) / (58/162) = 100/29
    r = compare([1, 2, 3], [4, 5, 7], test="welch")
    assert r["test"] == "welch" and (r["n_a"], r["n_b"]) == (3, 3)
    assert r["statistic"] == pytest.approx(-math.sqrt(10))
    assert r["p_value"] == pytest.approx(2 * sst.t.sf(math.sqrt(10), 100 / 29))
    assert r["p_value"] == pytest.approx(0.0419145, abs=1e-6)


@pytest.mark.parametrize("test", ["mannwhitney", "welch"])
def test_degenerate_comparisons(test):
    # one value in a sample: no test
    for a, b in (([1.0], [2.0, 3.0]), ([1.0, 2.0], [3.0])):
        r = compare(a, b, test=test)
        assert math.isnan(r["statistic"]) and math.isnan(r["p_value"])
        assert (r["n_a"], r["n_b"]) == (len(a), len(b))
    # every value equal: p = 1; U = n_a·n_b/2 = 3·2/2 = 3, t = 0
    r = compare([5.0] * 3, [5.0] * 2, test=test)
    assert r["p_value"] == 1.0
    assert r["statistic"] == (3.0 if test == "mannwhitney" else 0.0)


def test_welch_one_constant_sample_by_hand():
    # a = [500, 500, 500] (s² = 0), b = [400, 420, 440]: mean 420, s² = (400 + 0 + 400) / 2 = 400
    # SE² = 0 + 400/3 → t = 80 / √(400/3) = 80 / 11.547 = 6.928 = 4√3, df = n_b − 1 = 2
    r = compare([500.0] * 3, [400.0, 420.0, 440.0], test="welch")  # and no warning
    assert r["statistic"] == pytest.approx(4 * math.sqrt(3))
    assert r["p_value"] == pytest.approx(2 * sst.t.sf(4 * math.sqrt(3), 2))


def test_welch_zero_variance_different_means_is_nan():
    r = compare([1.0, 1.0], [2.0, 2.0], test="welch")
    assert math.isnan(r["statistic"]) and math.isnan(r["p_value"])


def test_compare_rejects_unknown_test():
    with pytest.raises(ValueError):
        compare([1, 2], [3, 4], test="t")


# --- over methods and seeds --------------------------------------------------------------------

RUNS = {
    # finals with last=1: 10, 30 → mean 20; AUCs (0+10)/2 = 5, (10+30)/2 = 20 → mean 12.5
    # agreement pooled: 0.5, 1.0, 0.75 (None ignored) → 2.25 / 3 = 0.75
    "rivc": [run([0, 10], [0.5, None]), run([10, 30], [1.0, 0.75])],
    # one seed: every interval is the point
    "r-stdp": [run([2, 4])],
}


def test_summarize_runs_by_hand():
    s = summarize_runs(RUNS, last=1, **FAST)
    json.dumps(s, allow_nan=False)  # strictly JSON
    rivc = s["rivc"]
    assert rivc["n_seeds"] == 2
    assert rivc["finals"] == [10.0, 30.0] and rivc["aucs"] == [5.0, 20.0]
    assert rivc["final_mean"] == 20.0
    # two seeds: percentile bootstrap of [10, 30] spans the two values (as [0, 1] above)
    assert rivc["final_ci"] == [10.0, 30.0]
    assert rivc["final_iqm"] == 20.0  # n < 4: the plain mean
    assert rivc["auc_mean"] == 12.5 and rivc["auc_ci"] == [5.0, 20.0]
    assert rivc["agreement_mean"] == pytest.approx(0.75) and rivc["agreement_n"] == 3
    stdp = s["r-stdp"]
    assert stdp["n_seeds"] == 1
    assert stdp["final_mean"] == 4.0 and stdp["final_ci"] == [4.0, 4.0]
    assert stdp["final_iqm_ci"] == [4.0, 4.0]
    assert stdp["auc_mean"] == 3.0 and stdp["auc_ci"] == [3.0, 3.0]
    assert stdp["agreement_mean"] is None and stdp["agreement_n"] == 0


def test_summarize_runs_default_last_5():
    # (20 + 30 + 40 + 50 + 60) / 5 = 40 for the one seed
    assert summarize_runs({"m": [ROWS]}, **FAST)["m"]["final_mean"] == 40.0


PAIR_RUNS = {
    # finals (last=1) 1, 2, 3; AUCs (0+1)/2, (0+2)/2, (0+3)/2 = 0.5, 1, 1.5
    # agreement pooled over iterations and seeds: 0.1, 0.2, 0.3
    "rivc": [run([0, 1], [0.1, 0.2]), run([0, 2], [None, 0.3]), run([0, 3])],
    # finals 4, 5, 6; AUCs 2, 2.5, 3; agreement 0.4, 0.5, 0.6
    "drl2snn": [run([0, 4], [0.4, None]), run([0, 5], [0.5, 0.6]), run([0, 6])],
    "single": [run([0, 9])],
}


@pytest.mark.parametrize("metric", ["final", "auc", "agreement"])
def test_pairwise_separated_by_hand(metric):
    # every metric separates the methods completely, 3 vs 3: U = 0, exact p = 2/20 = 0.1
    [r] = pairwise(PAIR_RUNS, [("rivc", "drl2snn")], metric=metric, last=1)
    assert (r["a"], r["b"], r["metric"], r["test"]) == ("rivc", "drl2snn", metric, "mannwhitney")
    assert (r["n_a"], r["n_b"]) == (3, 3)
    assert r["statistic"] == 0.0 and r["p_value"] == pytest.approx(0.1)
    means = {"final": (2.0, 5.0), "auc": (1.0, 2.5), "agreement": (0.2, 0.5)}[metric]
    assert (r["mean_a"], r["mean_b"]) == pytest.approx(means)


def test_pairwise_welch_and_json():
    rows = pairwise(PAIR_RUNS, [("rivc", "drl2snn"), ("rivc", "single")], test="welch", last=1)
    json.dumps(rows, allow_nan=False)
    # finals [1, 2, 3] vs [4, 5, 6]: s² = 1 each, SE² = 1/3 + 1/3 → t = −3 / √(2/3) = −3.674
    assert rows[0]["statistic"] == pytest.approx(-3 / math.sqrt(2 / 3))
    # one seed: no test, reported as None
    assert rows[1]["statistic"] is None and rows[1]["p_value"] is None
    assert (rows[1]["n_a"], rows[1]["n_b"]) == (3, 1)


def test_pairwise_errors():
    with pytest.raises(KeyError):
        pairwise(PAIR_RUNS, [("rivc", "nope")])
    with pytest.raises(ValueError):
        pairwise(PAIR_RUNS, [("rivc", "drl2snn")], metric="loss")
    with pytest.raises(ValueError):  # no agreement values at all
        pairwise(PAIR_RUNS, [("rivc", "single")], metric="agreement")
