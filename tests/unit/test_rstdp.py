import math

import numpy as np
import pytest
import torch

from rivc.learn.config import preset, resolve
from rivc.learn.learners import RSTDPLearner, Update, make_learner
from rivc.learn.rstdp import (
    RSTDPConfig,
    decay,
    modulated_eligibility,
    returns_to_go,
    rstdp_step,
    stdp_eligibility,
)
from rivc.runtime.collector import LocalCollector, TaskSpaces
from rivc.runtime.rstdp_net import RSTDPNet, grf_rates


def test_two_neuron_update_by_hand():
    # one pre, one post neuron, T = 5: pre spikes at t = 1 and 4, post at t = 2.
    # τ₊ = τ₋ = 2, τ_e = 4, A₊ = 1, A₋ = 0.5; λ = e^(−1/τ).
    pre = torch.tensor([1.0, 0, 0, 1, 0]).view(5, 1, 1)
    post = torch.tensor([0.0, 1, 0, 0, 0]).view(5, 1, 1)
    lp, le = math.exp(-0.5), math.exp(-0.25)  # 0.606531, 0.778801
    # t=2: post with pre trace λ₊ -> ξ = A₊·λ₊;  t=4: pre with post trace λ₋² -> ξ = −A₋·λ₋²
    # e(5) = λ_e³·A₊·λ₊ − λ_e·A₋·λ₋² = 0.143252
    e = stdp_eligibility(pre, post, a_plus=1.0, a_minus=0.5, lam_plus=decay(2.0),
                         lam_minus=decay(2.0), lam_e=decay(4.0))
    assert e.shape == (1, 1, 1)
    assert e.item() == pytest.approx(le**3 * lp - le * 0.5 * lp**2, abs=1e-6)
    assert e.item() == pytest.approx(0.143252, abs=1e-6)
    # reward modulation M = 2, η = 0.1, one step: Δw = 0.1·2·0.143252 = 0.028650
    delta = modulated_eligibility(e, torch.tensor([0]), torch.tensor([2.0]))
    w = rstdp_step(torch.tensor([[0.5]]), delta, 1, lr=0.1, w_min=0.0, w_max=1.0)
    assert w.item() == pytest.approx(0.5 + 0.028650, abs=1e-6)
    # bounds clip the weight
    assert rstdp_step(torch.tensor([[0.99]]), delta, 1, lr=1.0, w_min=0.0,
                      w_max=1.0).item() == 1.0


def test_only_the_action_taken_is_updated():
    e = torch.ones(2, 3, 4)  # 2 steps, 3 actions, 4 inputs
    delta = modulated_eligibility(e, torch.tensor([2, 2]), torch.tensor([1.0, -0.5]))
    assert delta[:2].abs().sum() == 0
    assert torch.equal(delta[2], torch.full((4,), 0.5))


def test_synaptic_scaling_keeps_row_sums():
    w = torch.tensor([[0.2, 0.2], [0.1, 0.3]])
    delta = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    out = rstdp_step(w, delta, 1, lr=0.2, w_min=0.0, w_max=1.0, row_sums=w.sum(1))
    torch.testing.assert_close(out.sum(1), w.sum(1))
    assert out[0, 0] > out[0, 1]


def test_returns_to_go_by_hand():
    # two episodes [1, 1, 1] and [1, 1], γ = 0.5
    g = returns_to_go(np.ones(5), np.array([0, 0, 1, 0, 1], bool), 0.5)
    assert g.tolist() == [1.75, 1.5, 1.0, 1.5, 1.0]


def test_gaussian_receptive_fields():
    r = grf_rates(torch.tensor([[0.0, 1.5]]), centers=3, radius=1.5)
    # centres -1.5, 0, 1.5 with width 1.5:
    # x = 0 -> [e^-0.5, 1, e^-0.5];  x = 1.5 -> [e^-2, e^-0.5, 1]
    e5, e2 = math.exp(-0.5), math.exp(-2.0)
    assert r.flatten().tolist() == pytest.approx([e5, 1, e5, e2, e5, 1], abs=1e-6)


def test_network_is_an_snn_with_integer_spike_counts():
    net = RSTDPNet(weight=torch.full((2, 14), 0.2), encoding="grf", centers=7, radius=1.5,
                   timesteps=15, threshold=2.0)
    counts = net(torch.zeros(3, 2))
    assert counts.shape == (3, 2)
    assert torch.equal(counts, counts.round()) and counts.max() <= 15
    back = RSTDPNet.from_bytes(net.to_bytes())
    assert torch.equal(back(torch.ones(2, 2)), net(torch.ones(2, 2)))


def test_learner_updates_weights_without_backprop():
    cfg = preset("tiny", method="r-stdp", episodes=3)
    lr = make_learner(resolve(cfg), spaces=TaskSpaces((4,), "float32", 2))
    assert isinstance(lr, RSTDPLearner) and lr.agreement(np.zeros((1, 4))) is None

    art = lr.policy(0)
    lr.buffer.add(LocalCollector(env_id="CartPole-v1", horizon=20, n_envs=3)
                  .collect(art, n_episodes=3).transitions)
    before = lr.net.weight.clone()
    assert lr.update(0) == Update(loss=None, steps=1)
    assert not torch.equal(before, lr.net.weight)
    torch.testing.assert_close(lr.net.weight.sum(1), before.sum(1))  # scaling


@pytest.mark.parametrize("kw,msg", [({"lr": 0.0}, "rstdp lr must be"),
                                    ({"centers": 1}, "rstdp centers must be"),
                                    ({"w_min": 1.0, "w_max": 0.5}, "w_min must be < w_max")])
def test_bad_rstdp_config(kw, msg):
    with pytest.raises(ValueError, match=msg):
        RSTDPConfig(**kw)
