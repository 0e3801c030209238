"""The Akida model of θq (rivc.learn.akida): the engine's output equals the QNN's levels."""

import numpy as np
import pytest
import torch

pytest.importorskip("akida")

from rivc.learn.akida import (  # noqa: E402
    AkidaError,
    check_fit,
    engine_levels_match,
    engine_outputs,
    plan,
    qnn_levels,
    to_policy,
)
from rivc.learn.chips import get_profile  # noqa: E402
from rivc.learn.convert import qnn_argmax  # noqa: E402
from rivc.learn.nets import cnn, mlp  # noqa: E402
from rivc.runtime import AkidaPolicy, load_artifact  # noqa: E402
from rivc.runtime.inputs import InputEncoding  # noqa: E402

CHIP = get_profile("akd1000")


def _random(net):
    """Random weights everywhere (not the equal output rows of a fresh net)."""
    for layer in net.layers:
        torch.nn.init.normal_(layer.weight)
    return net


def chip_mlp(seed, hidden=(64, 64)):
    torch.manual_seed(seed)
    kinds = ("linear",) * (len(hidden) + 1)
    return _random(mlp(4, hidden, 2, bits=4, layer_bits=CHIP.layer_bits(4, kinds),
                       inputs=InputEncoding(bounds=(1.0, 2.0, 0.5, 1.0))))


def chip_cnn(seed, hw=(84, 84)):
    torch.manual_seed(seed)
    convs = ((8, 3, 2, 0), (16, 3, 2, 1), (16, 3, 1, 1))
    kinds = ("conv",) * 3 + ("linear",) * 2
    return _random(cnn((3, *hw), 7, convs=convs, hidden=(32,), bits=4,
                       inputs=InputEncoding(scale=1 / 255), layer_bits=CHIP.layer_bits(4, kinds)))


def assert_layers_equal(net, policy, obs):
    levels = qnn_levels(net, obs)
    for i, want in enumerate(levels[:-1]):
        got = engine_outputs(policy, obs, upto=i + (policy.encoding == "levels"))
        want = want.permute(0, 2, 3, 1) if want.dim() == 4 else want
        assert np.array_equal(got.reshape(want.shape), want.numpy()), f"layer {i}"
    assert torch.equal(policy.sums(obs), levels[-1])
    assert torch.equal(policy(obs).argmax(-1), qnn_argmax(net, obs))
    torch.testing.assert_close(policy(obs), net(obs), rtol=0, atol=1e-5)


def test_the_engine_computes_the_activation_this_module_relies_on():
    assert engine_levels_match(seed=3) == 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mlp_on_akida_equals_the_qnn_layer_by_layer(seed):
    net = chip_mlp(seed)
    policy = to_policy(net, (4,))
    obs = torch.randn(2000, 4) * torch.tensor([1.0, 2.0, 0.5, 1.0])
    assert_layers_equal(net, policy, obs)
    assert check_fit(policy)[0]


@pytest.mark.parametrize("hw", [(84, 84), (47, 39)])
def test_cnn_on_akida_equals_the_qnn_layer_by_layer(hw):
    net = chip_cnn(0, hw)
    policy = to_policy(net, (3, *hw))
    obs = torch.randint(0, 256, (16, 3, *hw), dtype=torch.uint8)
    assert_layers_equal(net, policy, obs)


def test_mappable_cnn_maps_and_the_paper_cnn_does_not():
    ok, lines = check_fit(to_policy(chip_cnn(0), (3, 84, 84)))
    assert ok and all(line.maps for line in lines)
    torch.manual_seed(0)
    kinds = ("conv",) * 2 + ("linear",) * 2
    paper = _random(cnn((3, 84, 84), 7, convs=((8, 7, 2), (16, 5, 2)), hidden=(32,), bits=4,
                        inputs=InputEncoding(scale=1 / 255), layer_bits=CHIP.layer_bits(4, kinds)))
    ok, lines = check_fit(to_policy(paper, (3, 84, 84)))
    assert not ok
    assert [line.maps for line in lines][:2] != [True, True]
    assert any("Conv" in line.why for line in lines if not line.maps)


def test_the_policy_artifact_round_trips():
    net = chip_mlp(0, hidden=(16,))
    policy = to_policy(net, (4,))
    back = load_artifact(policy.to_bytes())
    assert isinstance(back, AkidaPolicy) and back.content_hash() == policy.content_hash()
    obs = torch.randn(50, 4)
    assert torch.equal(back(obs), policy(obs))
    with pytest.raises(ValueError, match="shape"):
        back(torch.zeros(2, 5))


def test_nets_that_have_no_exact_akida_model_are_refused():
    torch.manual_seed(0)
    with pytest.raises(AkidaError, match="4-bit weights"):
        plan(mlp(4, (8,), 2, bits=4, inputs=InputEncoding(bounds=(1.0,) * 4)), (4,))  # n = 15 > 7
    with pytest.raises(AkidaError, match="quantize its input"):
        plan(mlp(4, (8,), 2, bits=4, layer_bits=(3, 3)), (4,))
    with pytest.raises(AkidaError, match="sigma = 1"):
        plan(mlp(4, (8, 8), 2, bits=4, sigma=2.0, layer_bits=(3, 3, 3),
                 inputs=InputEncoding(bounds=(1.0,) * 4)),
             (4,))
    with pytest.raises(AkidaError, match="activations"):
        plan(mlp(4, (8,), 2, bits=3, inputs=InputEncoding(bounds=(1.0,) * 4)), (4,))
    even = cnn((3, 84, 84), 2, convs=((4, 3, 2, 1),), hidden=(), bits=4,
               inputs=InputEncoding(scale=1 / 255), layer_bits=(3, 3))
    with pytest.raises(AkidaError, match="padding 1"):
        plan(even, (3, 84, 84))
    with pytest.raises(TypeError, match="QNet"):
        plan("net", (4,))


def test_damaged_model_bytes_are_an_error_not_a_crash():
    """The engine is native code: 64 zero bytes crash it (SIGSEGV). Bytes from outside (here:
    through the artifact format, as from the network) are read in a child process first."""
    import dataclasses

    policy = to_policy(chip_mlp(0, hidden=(8,)), (4,))
    bad = load_artifact(dataclasses.replace(policy, fbz=bytes(64)).to_bytes())
    with pytest.raises(ValueError, match="crashed reading this model"):
        bad(torch.zeros(1, 4))


def test_padding_only_where_akida_same_is_torch_symmetric():
    net = cnn((3, 23, 23), 2, convs=((4, 3, 2, 0), (4, 3, 3, 1)), hidden=(), bits=4,
              inputs=InputEncoding(scale=1 / 255), layer_bits=(3, 3, 3))
    with pytest.raises(AkidaError, match="stride 3"):
        plan(net, (3, 23, 23))


class _Metrics(dict):
    """A board's inference metrics as the engine gives them (``names`` and item access); no
    board runs here, so its log is written out by hand."""

    @property
    def names(self):
        return list(self)


def test_the_board_power_figure_says_how_many_samples_back_it():
    from types import SimpleNamespace as Event

    from rivc.learn.akida_tools import MIN_POWER_SAMPLES, power_note, power_reading

    # inference from t = 1000 to 2400 ms, 70 frames; the meter logged every 140 ms from 860 ms
    metrics = _Metrics(inference_start=1000, inference_end=2400, inference_frames=70)
    events = [Event(ts=860 + 140 * i, power=100.0 + i) for i in range(13)]
    r = power_reading(metrics, events)
    # in the window: ts 1000 .. 2400 → i = 1 .. 11; the first is dropped → i = 2 .. 11
    assert r["samples"] == 10 and r["frames"] == 70 and r["duration_s"] == 1.4
    assert r["power_mw"] == sum(100.0 + i for i in range(2, 12)) / 10 == 106.5
    assert r["energy_uj_per_frame"] == pytest.approx(106.5 * 1.4 / 70 * 1e3)
    assert "mean of 10 meter samples over 1.40 s" in power_note(r)
    assert "rough" not in power_note(r)
    short = power_reading(_Metrics(inference_start=1000, inference_end=1300,
                                   inference_frames=5), events)
    assert short["samples"] == 2 and f"fewer than {MIN_POWER_SAMPLES}" in power_note(short)
    none = power_reading(_Metrics(inference_start=1000, inference_end=1100,
                                  inference_frames=1), events)
    assert none["power_mw"] is None and none["samples"] == 0
    assert power_note(none).startswith("no power reading (0 samples")
    assert power_reading(_Metrics(), events)["samples"] == 0


def test_the_power_window_grows_until_the_meter_has_its_samples():
    """A board that runs a batch at 0.1 ms a frame while a single call took 1 ms: the first
    batch (1 680 frames) lasts 0.168 s, two events, one sample; the second is scaled by its
    own duration to ≥ 1.68 s and holds ≥ 10. (No board here: its clock and meter are written
    out.)"""
    from types import SimpleNamespace as Event

    from rivc.learn.akida_tools import MIN_POWER_SAMPLES, _power_window

    class Board:
        def __init__(self):
            self.batches, self.metrics, self.power_events = [], _Metrics(), []

        def forward(self, x):
            n = len(x)
            self.batches.append(n)
            start = 10_000.0 * len(self.batches)
            end = start + 0.1 * n  # ms
            self.metrics = _Metrics(inference_start=start, inference_end=end,
                                    inference_frames=n)
            self.power_events = [Event(ts=start + 140 * i, power=50.0)
                                 for i in range(int((end - start) // 140) + 1)]

    board = Board()
    policy = type("P", (), {"model": board, "encode": staticmethod(lambda x: x)})()
    got = _power_window(policy, torch.zeros(1, 4), per_frame_s=1e-3)
    assert board.batches[0] in (1680, 1681) and len(board.batches) == 2  # ceil of 1680.0…
    assert got["samples"] >= MIN_POWER_SAMPLES and got["power_mw"] == 50.0
    assert got["duration_s"] >= MIN_POWER_SAMPLES * 0.14
