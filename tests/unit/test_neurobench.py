"""NeuroBench's metrics of θs (rivc.learn.neurobench), against rivc's own counts by hand.

What must hold (module docstring of rivc.learn.neurobench):

- The NeuroBench view fires rivc's spikes: run by ``neurobench.models.SNNTorchModel`` for T steps,
  NeuroBench's own neuron hooks record, per hidden layer and observation, the spike counts of
  ``snn.spike_counts`` — both neurons, MLP and CNN (stride, padding, flatten), ties included.
- ``ConnectionSparsity`` is the share of zero weights, ``Footprint`` the float32 parameter
  bytes plus snnTorch's 16 buffer bytes per neuron layer, ``ActivationSparsity``
  ``1 − Σ spikes / (T · hidden neurons)``.
- ``SynapticOperations``: ``Effective_ACs`` is rivc's synaptic-operation count over the
  non-zero synapses — rivc's own ``snn_ops`` count exactly when no weight is zero, larger by
  the events on zero-weight synapses otherwise; ``Effective_MACs`` is T × layer 1's non-zero
  products; ``Dense`` T × every synapse (padded taps excluded).
"""

from __future__ import annotations

import json

import pytest
import torch

pytest.importorskip("neurobench")

from rivc.deploy.report import (  # noqa: E402
    neurobench_markdown,
    neurobench_section,
    snn_ops,
    to_markdown,
)
from rivc.learn import neurobench as nbm  # noqa: E402
from rivc.runtime import kernels  # noqa: E402
from rivc.runtime.inputs import InputEncoding  # noqa: E402
from rivc.runtime.neuron import NEURONS  # noqa: E402
from rivc.runtime.snn import SNN, SNNLayer  # noqa: E402

T = 15
GRID = 7


@pytest.fixture(autouse=True, scope="module")
def _eager():
    """The simulation stays eager here (a compile of its kernels would cost more than these
    small nets' simulations; same numbers either way), on one thread, as the report runs."""
    before, threads = kernels.get_compile(), torch.get_num_threads()
    kernels.set_compile("off")
    torch.set_num_threads(1)
    yield
    kernels.set_compile(before)
    torch.set_num_threads(threads)


def _w(gen: torch.Generator, *shape: int, zeros: bool) -> torch.Tensor:
    """Integers in [−7, 7]: with ``zeros``, about one in fifteen is 0; without, odd only."""
    if zeros:
        return torch.randint(-GRID, GRID + 1, shape, generator=gen).float()
    return (2 * torch.randint(-4, 4, shape, generator=gen) + 1).clamp(-GRID, GRID).float()


def _mlp(neuron: str, *, zeros: bool = True, seed: int = 0) -> SNN:
    gen = torch.Generator().manual_seed(seed)
    dims = (5, 9, 7, 3)  # 4 features and the constant input
    layers = tuple(SNNLayer("linear", _w(gen, o, i, zeros=zeros), GRID)
                   for i, o in zip(dims, dims[1:]))
    return SNN(layers, sigma=1, neuron=neuron, timesteps=T, inputs=InputEncoding(constant=True))


def _cnn(neuron: str, *, zeros: bool = True, seed: int = 0) -> SNN:
    """Conv(2→3, k3, s2) → Conv(3→4, k3, pad 1) → FC 36→5 → FC 5→2 on [2, 7, 7]."""
    gen = torch.Generator().manual_seed(seed)
    layers = (SNNLayer("conv", _w(gen, 3, 2, 3, 3, zeros=zeros), GRID, stride=2),
              SNNLayer("conv", _w(gen, 4, 3, 3, 3, zeros=zeros), GRID, padding=1),
              SNNLayer("linear", _w(gen, 5, 36, zeros=zeros), GRID),
              SNNLayer("linear", _w(gen, 2, 5, zeros=zeros), GRID))
    return SNN(layers, sigma=1, neuron=neuron, timesteps=T)


def _obs(kind: str, n: int = 40, seed: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    if kind == "mlp":
        obs = torch.randn(n, 4, generator=gen)
        obs[0] = 0.0  # layer 1's current is the constant input's column alone
        obs[1, 2] = 0.0  # a zero input: no product in NeuroBench's effective MACs
        return obs
    return torch.rand(n, 2, 7, 7, generator=gen) * 2


NETS = [("mlp", _mlp), ("cnn", _cnn)]


def _hand_sparsity(snn: SNN, obs: torch.Tensor) -> float:
    counts = snn.spike_counts(obs)
    neurons = sum(c[0].numel() for c in counts)
    return 1.0 - sum(float(c.sum()) for c in counts) / (len(obs) * T * neurons)


@pytest.mark.parametrize("neuron", NEURONS)
@pytest.mark.parametrize("kind, make", NETS)
def test_the_views_spikes_are_rivcs(kind, make, neuron):
    snn, obs = make(neuron), _obs(kind)
    view = nbm.snn_view(snn)
    x = snn.inputs.prepare(obs)
    view.reset()
    with torch.no_grad():
        steps = [view(x) for _ in range(T)]
    p = torch.stack([out for out, _ in steps]).mean(0)
    torch.testing.assert_close(p, snn(obs), rtol=1e-5, atol=1e-5)
    # and through NeuroBench's hooks: neurobench_metrics raises unless every count is rivc's
    nb = nbm.neurobench_metrics(snn, obs, batch=16)
    assert nb["states"] == len(obs) and nb["timesteps"] == T
    assert nb["ActivationSparsity"] == pytest.approx(_hand_sparsity(snn, obs), abs=1e-12)


def test_a_view_that_fires_differently_is_refused(monkeypatch):
    snn, obs = _mlp("rate-exact"), _obs("mlp")
    real = nbm._if_neurons_class()

    class Late(real):
        def forward(self, current):
            s, v = super().forward(current)
            return torch.zeros_like(s), v

    monkeypatch.setattr(nbm, "_if_neurons_class", lambda: Late)
    with pytest.raises(RuntimeError, match="differ from rivc's simulator"):
        nbm.neurobench_metrics(snn, obs)


@pytest.mark.parametrize("kind, make", NETS)
def test_static_metrics_by_hand(kind, make):
    snn = make("rate-exact")
    nb = nbm.neurobench_metrics(snn, _obs(kind, n=8))
    weights = [la.weight for la in snn.layers]
    zeros = sum(int((w == 0).sum()) for w in weights)
    assert zeros > 0
    total = sum(w.numel() for w in weights)
    assert nb["ConnectionSparsity"] == round(zeros / total, 4)
    # float32 weights, and per snnTorch neuron layer its threshold and graded-spike factor
    # (float32) and reset mechanism (int64)
    assert nb["Footprint"] == 4 * total + 16 * (len(snn.layers) - 1)


@pytest.mark.parametrize("kind, make", NETS)
def test_synaptic_operations_relate_to_rivcs(kind, make):
    obs = _obs(kind)
    dense = make("rate-exact", zeros=False)
    nb, own = nbm.neurobench_metrics(dense, obs), nbm.rivc_counts(dense, obs)
    # no zero weight: NeuroBench's ACs are rivc's synaptic operations
    assert nb["Effective_ACs"] == pytest.approx(snn_ops(dense, obs)["synaptic_ops"], rel=1e-12)
    assert nb["Effective_MACs"] == pytest.approx(own["input_nonzero_products"], rel=1e-12)
    sparse = make("rate-exact", zeros=True)
    nb, own = nbm.neurobench_metrics(sparse, obs), nbm.rivc_counts(sparse, obs)
    assert nb["Effective_ACs"] == pytest.approx(own["nonzero_synaptic_ops"], rel=1e-12)
    assert nb["Effective_ACs"] < own["synaptic_ops"]  # rivc counts the zero-weight synapses too
    # layer 1 every step, its non-zero weights × non-zero inputs
    x = sparse.inputs.prepare(obs)
    first = sparse.layers[0]
    mask = (first.weight != 0).float()
    if first.kind == "conv":
        per = torch.nn.functional.conv2d((x != 0).float(), mask, stride=first.stride)
    else:
        per = torch.nn.functional.linear((x != 0).float(), mask)
    assert nb["Effective_MACs"] == pytest.approx(T * float(per.flatten(1).sum(1).mean()))
    assert own["input_nonzero_products"] == pytest.approx(nb["Effective_MACs"])


def test_dense_counts_every_synapse_t_times_without_padded_taps():
    snn = _cnn("rate-exact")
    nb = nbm.neurobench_metrics(snn, _obs("cnn", n=4))
    # conv1: 27 outputs × 18 taps; conv2 on 3×3 with pad 1: in-bounds taps of the 9 outputs
    # 4 corners × 4 + 4 edges × 6 + 9 = 49 per in-channel, × 3 in × 4 out; FC 36·5, 5·2
    assert nb["Dense"] == T * (27 * 18 + 49 * 3 * 4 + 36 * 5 + 5 * 2)
    assert nbm.rivc_counts(snn, _obs("cnn", n=4))["fpnn_macs"] == 27 * 18 + 36 * 27 + 180 + 10


def test_grid_bits_and_closed_loop_score():
    layer = SNNLayer("linear", torch.tensor([[7.0, -7.0]]), 7)
    assert nbm.grid_bits(layer) == 4  # −7..7: 15 values
    assert nbm.grid_bits(SNNLayer("linear", torch.tensor([[15.0, 1.0]]), 15)) == 5
    assert nbm.grid_bits(SNNLayer("linear", torch.tensor([[0.5, 1.0]]), 1)) == 32
    returns = [float(v) for v in range(1, 41)]  # 40 episodes: the lowest 2 are the risk
    s = nbm.closed_loop_score(returns)
    assert s == {"episodes": 40, "avg": 20.5, "std": pytest.approx((1599 / 12) ** 0.5),
                 "risk": 1.5}
    assert nbm.closed_loop_score([3.0] * 19)["risk"] is None
    with pytest.raises(ValueError):
        nbm.closed_loop_score([])


def _cartpole_snn() -> SNN:
    """4 features → 8 → 2 actions (the tiny preset's CartPole)."""
    gen = torch.Generator().manual_seed(3)
    return SNN((SNNLayer("linear", _w(gen, 8, 4, zeros=True), GRID),
                SNNLayer("linear", _w(gen, 2, 8, zeros=True), GRID)), sigma=1,
               neuron="rate-exact", timesteps=T)


def test_the_report_has_the_neurobench_rows():
    from rivc.learn.config import preset

    obs = _obs("mlp", n=12)
    section = neurobench_section(preset("tiny"), _cartpole_snn(), obs, score_episodes=3,
                                 progress=lambda s: None)
    assert [r["metric"] for r in section["rows"]] == list(nbm.NOTES)
    assert section["score"]["episodes"] == 3 and section["score"]["risk"] is None
    json.dumps(section)  # the report's JSON holds it as it is
    report = {"env": "CartPole-v1", "method": "rivc", "machine": "m", "states": 12, "rows": [],
              "paper_table3": {}, "energy_source": "e", "neurobench": section}
    md = to_markdown(report)
    assert "## NeuroBench" in md and "| Effective_ACs |" in md and "Closed-loop score" in md
    for note in nbm.NOTES.values():
        assert note in md


def test_without_the_extra_the_report_says_what_to_install(monkeypatch):
    from rivc import extras
    from rivc.learn.config import preset

    real = extras.importlib.import_module

    def missing(name, *a, **k):
        if name == "neurobench":
            raise ImportError("No module named 'neurobench'")
        return real(name, *a, **k)

    monkeypatch.setattr(extras.importlib, "import_module", missing)
    section = neurobench_section(preset("tiny"), _cartpole_snn(), _obs("mlp", n=4),
                                 score_episodes=2, progress=lambda s: None)
    assert "pip install 'rivc[neurobench]'" in section["error"] and "rows" not in section
    assert section["score"]["episodes"] == 2  # the score needs no NeuroBench
    assert "Not run:" in "\n".join(neurobench_markdown(section))


def test_a_runs_metrics_carry_neurobench_every_n_iterations(tmp_path):
    """``rivc train --neurobench 2``: rows 0 and 2 (every 2nd, and the last) carry NeuroBench's
    metrics; row 1 none."""
    from rivc.learn.config import preset
    from rivc.learn.run import read_metrics, train

    rows = read_metrics(train(preset("tiny", iterations=3, neurobench=2), tmp_path / "run",
                              progress=lambda s: None))
    keys = set(nbm.ITERATION_KEYS.values())
    assert [keys <= set(r) for r in rows] == [True, False, True]
    assert all(r["nb_activation_sparsity"] is not None for r in (rows[0], rows[2]))


def test_the_iterations_metrics_are_of_the_policy_that_collected_its_states():
    """The row's sparsity is 1 − Σ spikes / (T · hidden neurons) of the policy that collected
    the iteration's states (before the update), on those states; its Effective_ACs rivc's
    count over the non-zero synapses."""
    from rivc.learn.config import preset, resolve
    from rivc.learn.learners import make_learner
    from rivc.learn.loop import run_iteration
    from rivc.learn.run import _collector_for

    cfg = resolve(preset("tiny", neurobench=1))
    collector = _collector_for(cfg)
    try:
        learner = make_learner(cfg, spaces=collector.spaces())
        learner.policy(0)
        collecting = learner.snn()
        row = run_iteration(learner, collector, 0)
    finally:
        collector.close()
    data = learner.buffer.tensors()
    obs = data["obs"][data["policy_version"] == 0]
    assert 0 < len(obs) <= nbm.ITERATION_STATES
    own = nbm.rivc_counts(collecting, obs)
    assert row["nb_activation_sparsity"] == pytest.approx(own["activation_sparsity"], abs=1e-12)
    assert row["nb_effective_acs"] == pytest.approx(own["nonzero_synaptic_ops"], rel=1e-9)
    assert row["nb_connection_sparsity"] == pytest.approx(own["connection_sparsity"], abs=1e-4)
    assert learner.snn() is not collecting  # the update changed θs after the measurement


def test_a_failed_measurement_is_the_rows_not_the_runs(monkeypatch):
    from rivc.learn.loop import field_metrics

    class Learner:
        cfg = type("Cfg", (), {"neurobench": 1, "iterations": 3})()

        def snn(self):
            return _cartpole_snn()

    def fails(*a, **k):
        raise RuntimeError("the NeuroBench view's spikes differ")

    monkeypatch.setattr(nbm, "neurobench_metrics", fails)
    row = field_metrics(Learner(), _obs("mlp", n=4), 1)
    assert row["nb_error"] == "RuntimeError: the NeuroBench view's spikes differ"
    assert row["nb_activation_sparsity"] is None and row["neurobench_s"] >= 0


def test_neurobench_in_a_run_needs_the_extra_before_anything_is_written(tmp_path, monkeypatch):
    from rivc.extras import MissingExtra
    from rivc.learn.config import preset
    from rivc.learn.run import train

    def missing():
        raise MissingExtra("neurobench is not installed")

    monkeypatch.setattr(nbm, "_packages", missing)
    with pytest.raises(MissingExtra, match="neurobench"):
        train(preset("tiny", neurobench=1), tmp_path / "run",
              progress=lambda s: None)
    assert not (tmp_path / "run").exists()
