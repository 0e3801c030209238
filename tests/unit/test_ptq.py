"""Post-training quantization onto a chip's grid (rivc.learn.ptq, docs/method.md §4)."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from rivc.learn.chips import get_profile
from rivc.learn.convert import convert
from rivc.learn.nets import cnn, mlp
from rivc.learn.ptq import needs_post_quantization, post_quantize
from rivc.runtime.formats import load_artifact
from rivc.runtime.inputs import InputEncoding

HAS_AKIDA = importlib.util.find_spec("akida") is not None


def _hand_net():
    """2 inputs (bounds 1), 2 ReLU units, 2 actions, a first-layer weight of exactly 3.5 steps."""
    net = mlp(2, (2,), 2, bits=32, activation="relu")
    with torch.no_grad():
        net.layers[0].weight.copy_(torch.tensor([[1.0, 0.5], [-0.25, 2.0]]))
        net.layers[1].weight.copy_(torch.tensor([[1.0, -1.0], [0.5, 0.5]]))
    return net


def test_the_rule_on_a_hand_worked_example():
    # λ_1 (percentile 100) on the states [1, 0] and [0, 1]: relu(W_1 x) = [1, 0] and [0.5, 2]
    # → λ_1 = 2. W'_1 = W_1/2, max 1 → G_1 = ⌊7/1⌋ = 7 (odd); w_1 = round(7·W'_1) =
    # [[3.5→4, 1.75→2], [−0.875→−1, 7]] (round half to even). W'_2 = W_2·λ_1 = [[2, −2], [1, 1]],
    # G_2 = 7/2 = 3.5, w_2 = round(3.5·W'_2) = [[7, −7], [3.5→4, 3.5→4]].
    states = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    pq = post_quantize(_hand_net(), states, profile="akd1000", input_bounds=(1.0, 1.0),
                       percentile=100)
    assert pq.meta["lambdas"] == [2.0]
    assert pq.layers[0].grid == 7 and pq.layers[1].grid == 3.5
    assert pq.layers[0].weight.tolist() == [[4.0, 2.0], [-1.0, 7.0]]
    assert pq.layers[1].weight.tolist() == [[7.0, -7.0], [4.0, 4.0]]
    assert pq.bounds == (7, 7) and pq.activation_bits == 4
    # x = [1, 0]: q = [15, 0], S_1 = [60, −15]; level = ⌊15·S/(15·7) + ½⌋ = [⌊9.07⌋, 0] = [9, 0]
    # S_2 = w_2·[9, 0] = [63, 36]; P = S_2/(G_2·n_a) = [63, 36]/52.5 = [1.2, 0.6857…]
    levels = pq.levels(torch.tensor([[1.0, 0.0]]))
    assert levels[0].tolist() == [[9, 0]]
    assert levels[1].tolist() == [[63, 36]]
    assert torch.allclose(pq.q_values(torch.tensor([[1.0, 0.0]])),
                          torch.tensor([[1.2, 36 / 52.5]]))


def test_round_half_up_and_clip_at_the_top_level():
    # x = [0.4, 0.4] (q = 6, 6): S_1 = [36, 36]; 15·36/105 = 5.14 → 5. x = [1, 1]: S_1 = [90,
    # 90], 15·90/105 = 12.86 → 13; the second unit: [−15 + 105] = 90 → 13 too.
    pq = post_quantize(_hand_net(), torch.tensor([[1.0, 0.0], [0.0, 1.0]]), profile="akd1000",
                       input_bounds=(1.0, 1.0), percentile=100)
    assert pq.levels(torch.tensor([[0.4, 0.4]]))[0].tolist() == [[5, 5]]
    assert pq.levels(torch.tensor([[1.0, 1.0]]))[0].tolist() == [[13, 13]]
    # a level past n_a is clipped: twice the bound saturates at 15
    big = pq.levels(torch.tensor([[1.0, 1.0]]) * 3)
    assert big[0].max().item() <= 15


@pytest.mark.parametrize(("profile", "bits", "want"), [
    ("ideal", 32, False), ("akd1000", 32, True), ("cap8", 32, True), ("cap8", 8, False),
    ("cap8", 16, True), ("akd1000", 4, True),
])
def test_which_nets_are_post_quantized(profile, bits, want):
    net = mlp(4, (8,), 2, bits=bits)
    if profile == "akd1000" and bits == 4:  # a QNN on the chip's grids is not; one off them is
        on_grid = mlp(4, (8,), 2, bits=4, layer_bits=get_profile("akd1000").layer_bits(
            4, ("linear", "linear")))
        assert not needs_post_quantization(on_grid, profile)
    assert needs_post_quantization(net, profile) is want


def test_cap8_uses_the_same_rule_for_a_finer_qnn_and_fp32():
    torch.manual_seed(3)
    for bits in (16, 32):
        net = mlp(4, (16, 16), 2, bits=bits)
        snn = convert(net, profile="cap8")
        assert snn.meta["post_quantized"] and snn.timesteps == 255
        for la in snn.layers:
            assert la.weight.abs().max() <= 255
            assert torch.equal(la.weight, la.weight.round())


@pytest.mark.parametrize(("activation", "constant"), [("relu", True), ("relu", False),
                                                       ("relu_q", False)])
def test_the_snn_first_layer_equals_the_reference(activation, constant):
    torch.manual_seed(0)
    net = mlp(4, (32, 32), 2, bits=32, activation=activation,
              inputs=InputEncoding(constant=constant))
    states = torch.randn(2000, 4)
    pq = post_quantize(net, states, profile="akd1000", input_bounds=(1.0,) * 4)
    counts = pq.snn().spike_counts(states)
    assert torch.equal(counts[0].to(torch.int64), pq.levels(states)[0])
    assert pq.layers[0].grid % 2 == 1


def test_a_fractional_output_grid_travels_in_the_file():
    torch.manual_seed(1)
    net = mlp(4, (8,), 2, bits=32, activation="relu")
    snn = post_quantize(net, torch.randn(64, 4), profile="akd1000",
                        input_bounds=(1.0,) * 4).snn()
    assert not float(snn.layers[-1].grid).is_integer()
    back = load_artifact(snn.to_bytes())
    assert back.layers[-1].grid == snn.layers[-1].grid
    x = torch.randn(32, 4)
    assert torch.equal(back(x), snn(x))


def test_bad_inputs_are_refused():
    net = mlp(4, (8,), 2, bits=32, activation="relu")
    with pytest.raises(ValueError, match="calibrates its activation ranges on states"):
        post_quantize(net, None, profile="akd1000")
    with pytest.raises(ValueError, match="sets no grid"):
        post_quantize(net, torch.randn(8, 4), profile="ideal")
    with pytest.raises(TypeError, match="QNet"):
        post_quantize(object(), None, profile="akd1000")


@pytest.mark.skipif(not HAS_AKIDA, reason="needs the akida engine (extra 'deploy')")
@pytest.mark.parametrize(("activation", "constant"), [("relu", True), ("relu", False),
                                                       ("relu_q", False)])
def test_the_engine_equals_the_post_quantized_net_layer_by_layer(activation, constant):
    from rivc.learn.akida import engine_outputs, to_policy

    torch.manual_seed(0)
    net = mlp(4, (32, 32), 2, bits=32, activation=activation,
              inputs=InputEncoding(constant=constant))
    states = torch.randn(3000, 4)
    pq = post_quantize(net, states, profile="akd1000", input_bounds=(1.0,) * 4)
    policy = to_policy(pq, (4,))
    levels = pq.levels(states)
    for i, want in enumerate(levels):  # engine layer 0 is the InputData
        got = engine_outputs(policy, states, upto=i + 1).reshape(len(states), -1)
        assert (got == want.numpy()).all(), f"layer {i}"
    assert torch.equal(policy(states), pq.q_values(states))


@pytest.mark.skipif(not HAS_AKIDA, reason="needs the akida engine (extra 'deploy')")
def test_the_engine_equals_a_post_quantized_cnn_on_frames():
    from rivc.learn.akida import AkidaError, to_policy

    torch.manual_seed(2)
    net = cnn((1, 21, 21), 3, convs=((4, 3, 2, 0), (4, 3, 1, 0)), hidden=(16,), bits=32,
              activation="relu", inputs=InputEncoding(scale=1 / 255))
    obs = torch.randint(0, 256, (200, 1, 21, 21), dtype=torch.uint8)
    pq = post_quantize(net, obs, profile="akd1000")
    assert pq.bounds == (127, 7, 7, 7)
    assert torch.equal(to_policy(pq, (1, 21, 21)).sums(obs), pq.levels(obs)[-1])
    biased = cnn((1, 21, 21), 3, convs=((4, 3, 2, 0),), hidden=(16,), bits=32,
                 activation="relu", inputs=InputEncoding(scale=1 / 255, constant=True))
    with pytest.raises(AkidaError, match="1 or 3 channels"):
        to_policy(post_quantize(biased, obs, profile="akd1000"), (1, 21, 21))


@pytest.mark.parametrize("constant", [False, True])
def test_a_post_quantized_snn_goes_through_nir_and_back(constant):
    pytest.importorskip("nir")
    from rivc.deploy.nir import from_nir, to_nir

    torch.manual_seed(4)
    net = mlp(4, (8, 8), 2, bits=32, activation="relu", inputs=InputEncoding(constant=constant))
    snn = post_quantize(net, torch.randn(256, 4), profile="akd1000",
                        input_bounds=(1.0,) * 4).snn()
    graph = to_nir(snn, obs_shape=(4,))
    assert graph.metadata["n_L"] == snn.layers[-1].grid  # the fractional scale, not int()
    back = from_nir(graph)
    x = torch.randn(64, 4)
    assert torch.equal(back(x), snn(x))


@pytest.mark.skipif(not HAS_AKIDA, reason="needs the akida engine (extra 'deploy')")
def test_a_qnn_whose_level_has_ties_is_still_refused_by_the_akida_builder():
    # levels 10 on the input and 3-bit first-layer weights: B = 10·7 / gcd(15, 70) = 14, even;
    # the QNN rounds its ties half to even, Akida half up, so there is no exact model
    from rivc.learn.akida import AkidaError, plan

    net = mlp(2, (4,), 2, bits=4, layer_bits=(3, 3),
              inputs=InputEncoding(bounds=(1.0, 1.0), levels=10))
    with pytest.raises(AkidaError, match="even"):
        plan(net, (2,))


def test_neurobench_counts_a_post_quantized_weight_in_the_chips_bits():
    from rivc.learn.neurobench import _weight_bits, grid_bits

    torch.manual_seed(5)
    snn = post_quantize(mlp(4, (8,), 2, bits=32), None, profile="akd1000",
                        input_bounds=(1.0,) * 4).snn()
    assert snn.layers[0].grid > 7  # a scale finer than the range: not the weight's width
    assert _weight_bits(snn) == [4, 4]  # |w| ≤ 7: Akida's signed 4 bits
    assert grid_bits(snn.layers[0]) > 4  # read as a QNN's grid it would be overstated


def test_fewer_timesteps_give_as_few_levels():
    from rivc.learn.ptq import timestep_bits

    assert [timestep_bits(t) for t in (1, 3, 15, 20, 255)] == [1, 2, 4, None, 8]
    torch.manual_seed(6)
    net = mlp(4, (8,), 2, bits=32, activation="relu")
    states = torch.randn(128, 4)
    pq = post_quantize(net, states, profile="cap8", activation_bits=4)  # T = 15 on cap8
    assert pq.activation_bits == 4 and pq.levels(states)[0].max() <= 15
    assert post_quantize(net, states, profile="cap8").activation_bits == 8
