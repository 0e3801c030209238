"""Edges of the first-hour changes an adversarial review found: hardware runs one episode at
a time, an assignment's samples must fit the edge's frame limit, a NeuroBench failure leaves
the rest of the report, the methods figure with no compared method and with an outlying seed,
the lazy parts of a chip backend pickle, and the Akida backend's old names still import."""

import pickle
import sys

import pytest

from rivc import protocol as P
from rivc.learn.evaluate import _lockstep
from rivc.runtime.edge import DEFAULT_LOCKSTEP_ENVS, Edge, EdgeError
from rivc.task import TaskConfig


def test_hardware_runs_one_episode_at_a_time():
    assert _lockstep("PanTiltRobot-v0", None) == 1
    assert _lockstep("CartPole-v1", None) == DEFAULT_LOCKSTEP_ENVS
    assert _lockstep("PanTiltRobot-v0", 1) == 1
    with pytest.raises(ValueError, match="drives hardware.*--envs 2"):
        _lockstep("PanTiltRobot-v0", 2)
    with pytest.raises(ValueError, match="envs must be an integer in"):
        _lockstep("CartPole-v1", 0)


def _assign(n: int) -> P.Assign:
    return P.Assign(version=0, policy_hash="0" * 64, runtime="rivc-snn", beta=1.0,
                    episode_ids=list(range(n)), episode_seeds=list(range(n)),
                    action_seeds=list(range(n)))


def test_an_assignment_must_fit_the_edges_frame_limit():
    edge = Edge(task=TaskConfig(horizon=100_000), log=lambda s: None)
    try:
        edge._check_assign(_assign(16))  # 16 × 10^5 steps × 96 B ≈ 147 MiB < 256 MiB
        with pytest.raises(EdgeError, match="1024 episodes of T = 100000 steps.*frame limit"):
            edge._check_assign(_assign(1024))  # ≈ 9.2 GiB: refused before it runs
        edge.horizon = 100
        edge._check_assign(_assign(1024))
    finally:
        edge.close()


def test_a_neurobench_failure_is_a_line_of_the_report(monkeypatch):
    import torch

    from rivc.deploy.report import neurobench_section
    from rivc.learn import neurobench as nbm
    from rivc.learn.config import preset, resolve
    from rivc.runtime.snn import SNN, SNNLayer

    snn = SNN(layers=(SNNLayer("linear", torch.ones(8, 4), 1),
                      SNNLayer("linear", torch.ones(2, 8), 1)), sigma=1.0, timesteps=3,
              neuron="rate-exact")

    def broken(*a, **k):
        raise RuntimeError("spikes differ in layer 1")

    monkeypatch.setattr(nbm, "neurobench_metrics", broken)
    section = neurobench_section(resolve(preset("tiny")), snn, torch.zeros(4, 4), 2,
                                 progress=lambda s: None)
    assert "RuntimeError: spikes differ in layer 1" in section["error"]
    assert len(section["score"]) >= 1  # the closed-loop score is still there


def _rows(final: float, n: int = 10) -> list[dict]:
    return [{"iteration": i, "reward_mean": 100.0 if i < n - 5 else final} for i in range(n)]


def test_the_methods_figure_shows_every_seed_and_draws_without_a_compared_method(tmp_path):
    pytest.importorskip("matplotlib")
    from rivc.experiments.report import Grid, figure_curves

    grid = Grid(tmp_path, {"tiny": {"rivc__k2-ideal": {0: _rows(100.0)}}})
    assert figure_curves(grid, ["tiny"], tmp_path / "none", groups=("rivc",)) != []
    seeds = {s: _rows(100.0) for s in range(5)} | {5: _rows(0.0)}
    grid = Grid(tmp_path, {"tiny": {"rivc": seeds}})
    import matplotlib.pyplot as plt

    closed = []
    monkey = plt.close
    try:
        plt.close = lambda fig=None: closed.append(fig)
        figure_curves(grid, ["tiny"], tmp_path / "out")
    finally:
        plt.close = monkey
    box = closed[0].axes[1]
    lo, hi = box.get_ylim()
    assert lo < 0.0 < 100.0 < hi  # the seed that fell to 0 is inside the strip
    plt.close(closed[0])


def test_lazy_backend_parts_pickle_and_the_old_names_import():
    from rivc.learn.akida_chip import AKIDA_CHIP

    for part in (AKIDA_CHIP.build, AKIDA_CHIP.plan, AKIDA_CHIP.fit_run, AKIDA_CHIP.export):
        again = pickle.loads(pickle.dumps(part))
        assert again == part and again.target == part.target
    from rivc.learn.akida_chip import CHIP, akida_ops, fit_run  # moved to akida_tools

    assert CHIP == "akd1000" and callable(fit_run) and callable(akida_ops)
    assert "rivc.learn.akida_tools" in sys.modules
