import math

import pytest
import torch

from rivc.learn.cvi import cvi_targets, dqn_targets, mellowmax
from rivc.runtime.sampler import softmax_policy

# A 2-state, 2-action MDP, with the target network's values
#   P(s0; θ⁻) = [1, 2],  P(s1; θ⁻) = [0, 4]
# β = 1:  m P(s0) = log((e^1 + e^2)/2) = 1.620115,  m P(s1) = log((1 + e^4)/2) = 3.325003
P = torch.tensor([[1.0, 2.0], [0.0, 4.0]], dtype=torch.float64)
MM_S0, MM_S1 = 1.620115, 3.325003


def test_mellowmax_by_hand():
    mm = mellowmax(P, 1.0)
    assert mm.tolist() == pytest.approx([MM_S0, MM_S1], abs=1e-6)
    # β = 2 on s0: log((e^2 + e^4)/2)/2 = log(30.99361)/2 = 1.716890
    assert mellowmax(P[0], 2.0).item() == pytest.approx(1.716890, abs=1e-6)


def test_mellowmax_limits():
    assert mellowmax(P, 1e-6).tolist() == pytest.approx([1.5, 2.0], abs=1e-5)  # mean
    assert mellowmax(P, 1e4).tolist() == pytest.approx([2.0, 4.0], abs=1e-3)  # max


def targets(terminated, alpha=0.5, gamma=0.9, beta=1.0):
    # transition (s0, a=0, r=1, s'=s1)
    return cvi_targets(p_next=P[1:2], p_now=P[0:1], actions=torch.tensor([0]),
                       rewards=torch.tensor([1.0]), terminated=torch.tensor([terminated]),
                       alpha=alpha, beta=beta, gamma=gamma).item()


def test_cvi_target_not_terminal():
    # y = 1 + 0.9·3.325003 + 0.5·(1 − 1.620115) = 1 + 2.992503 − 0.310057 = 3.682445
    assert targets(False) == pytest.approx(3.682445, abs=1e-6)


def test_cvi_target_terminated():
    # no bootstrap: y = 1 + 0.5·(1 − 1.620115) = 0.689942
    assert targets(True) == pytest.approx(0.689942, abs=1e-6)


def test_truncation_bootstraps():
    # A time-limit truncation is terminated=False: the same target as any non-terminal step.
    assert targets(False) == pytest.approx(3.682445, abs=1e-6)


def test_alpha_zero_is_soft_value_iteration():
    # y = 1 + 0.9·3.325003 = 3.992503
    assert targets(False, alpha=0.0) == pytest.approx(3.992503, abs=1e-6)


def test_dqn_target_by_hand():
    y = dqn_targets(p_next=P[1:2], rewards=torch.tensor([1.0]), terminated=torch.tensor([False]),
                    gamma=0.9)
    assert y.item() == pytest.approx(1 + 0.9 * 4.0)


def test_softmax_policy():
    pi = softmax_policy(P[0], 1.0)
    e = math.e
    assert pi.tolist() == pytest.approx([e / (e + e * e), e * e / (e + e * e)])


@pytest.mark.parametrize("kw,msg", [({"alpha": 1.5}, "alpha must be in"),
                                    ({"beta": 0.0}, "beta must be > 0"),
                                    ({"gamma": -0.1}, "gamma must be in")])
def test_bad_coefficients(kw, msg):
    args = dict(alpha=0.5, beta=1.0, gamma=0.9) | kw
    with pytest.raises(ValueError, match=msg):
        cvi_targets(p_next=P, p_now=P, actions=torch.tensor([0, 1]), rewards=torch.zeros(2),
                    terminated=torch.zeros(2, dtype=torch.bool), **args)
