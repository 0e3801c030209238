"""The comparison on the chip (issue 22): every method that maps collects its samples on the
Akida engine, the fp32 ones post-training quantized onto AKD1000 (rivc.learn.ptq); the grid
runs, resumes and reports."""

import json
import subprocess
import sys

import pytest

from rivc.experiments.suites import chip_fallbacks, experiment_specs
from rivc.learn.run import read_metrics

pytest.importorskip("akida")
pytest.importorskip("scipy")


def rivc(*args):
    proc = subprocess.run([sys.executable, "-m", "rivc.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc


def test_which_runs_collect_on_the_chip():
    specs = {(s.preset, s.method): s.overrides
             for s in experiment_specs("methods", scale="tiny", seeds=(0,), chip="akida")}
    assert all(o["profile"] == "akd1000" for o in specs.values())
    on_chip = {k for k, o in specs.items() if o.get("runtime") == "akida"}
    for m in ("rivc", "rivc-no-gio", "rivc-no-quant", "drl2snn", "drl2snn-nobias"):
        assert ("tiny", m) in on_chip
    # FPNN-CVI's samples come from its fp32 net, R-STDP trains the SNN itself; DRL2SNN's bias
    # would need a second input channel on frames
    for k in (("tiny", "fpnn-cvi"), ("tiny", "r-stdp"), ("tiny-visual-servo-akida", "drl2snn")):
        assert k in specs and k not in on_chip
    assert ("tiny-visual-servo-akida", "drl2snn-nobias") in on_chip
    # the one that the chip's backend takes but whose net does not map is said, with why
    lines = chip_fallbacks(experiment_specs("methods", scale="tiny", seeds=(0, 1), chip="akida"),
                           "akida")
    assert len(lines) == 2 and all(ln.startswith("drl2snn on tiny-") for ln in lines)
    assert all("input channel" in ln and "simulator" in ln for ln in lines)
    with pytest.raises(ValueError, match="does not run on a chip"):
        experiment_specs("robot", scale="tiny", seeds=(0,), chip="akida")
    with pytest.raises(ValueError, match="chip must be one of"):
        experiment_specs("methods", scale="tiny", seeds=(0,), chip="loihi")


def test_a_chip_grid_runs_resumes_and_reports(tmp_path):
    out = tmp_path / "chip"
    args = ["experiment", "agreement", "--scale", "tiny", "--seeds", 0, "--chip", "akida",
            "--workers", 1, "--out", out]
    first = rivc(*args).stdout
    assert "grid of 4 runs" in first and "0 done already" in first
    for method in ("rivc", "rivc-no-gio", "rivc-no-quant", "drl2snn"):
        run = out / "tiny" / method / "seed0"
        cfg = json.loads((run / "config.json").read_text())
        assert (cfg["profile"], cfg["runtime"]) == ("akd1000", "akida")
        assert (run / "akida_policy.safetensors").stat().st_size > 0
        rows = read_metrics(run)
        assert len(rows) == 2 and all(0.0 <= r["agreement"] <= 1.0 for r in rows)
    again = rivc(*args).stdout
    assert "4 done already, 0 to run" in again
    report = (out / "report.md").read_text()
    assert "agreement of rivc above 80%" in report


def test_a_post_quantized_method_on_the_engine_is_its_reference(tmp_path):
    """drl2snn trained with --runtime akida: the engine model the run kept equals the post-
    quantized net of its θf, level for level, on the states it collected."""
    from rivc.learn.akida import engine_outputs
    from rivc.learn.buffer import ReplayBuffer
    from rivc.learn.config import resolve
    from rivc.learn.learners import GradientLearner
    from rivc.learn.run import load_config
    from rivc.runtime.collector import task_spaces
    from rivc.runtime.formats import load_policy_file

    run = tmp_path / "run"
    rivc("train", "--preset", "tiny", "--method", "drl2snn", "--profile", "akd1000",
         "--runtime", "akida", "--out", run, "--quiet")
    cfg = resolve(load_config(run))
    learner = GradientLearner(cfg, spaces=task_spaces(cfg.task))
    last = sorted((run / "checkpoints").iterdir())[-1]
    learner.load_state(last)
    learner.buffer = ReplayBuffer.load(last / "buffer.npz")
    states = learner.buffer.tensors()["obs"]
    pq = learner.post_training()
    assert pq is not None and pq.inputs.constant
    policy = learner.chip_policy()
    levels = pq.levels(states)
    for i, want in enumerate(levels):
        got = engine_outputs(policy, states, upto=i + 1).reshape(len(states), -1)
        assert (got == want.numpy()).all()
    kept = load_policy_file(run / "akida_policy.safetensors")
    assert kept.n_actions == 2 and kept.inputs.constant


def test_deploy_check_and_export_take_a_post_quantized_run(tmp_path):
    run = tmp_path / "run"
    rivc("train", "--preset", "tiny", "--method", "rivc-no-quant", "--profile", "akd1000",
         "--out", run, "--quiet")
    out = rivc("deploy", "check", run, "--chip", "akida").stdout
    assert "maps onto AKIDA" in out
    rivc("deploy", "akida", run, "--out", tmp_path / "p.fbz")
    assert (tmp_path / "p.fbz").stat().st_size > 0


def test_the_chip_bit_sweep_trains_on_the_grid_then_quantizes_after_training(tmp_path):
    specs = {s.name: s.overrides for s in experiment_specs(
        "bits", scale="tiny", seeds=(0,), chip="akida", tasks=("CartPole-v1",))}
    assert specs == {
        "tiny/rivc__k2-akd1000/seed0": {"bits": 2, "profile": "akd1000", "runtime": "akida"},
        "tiny/rivc/seed0": {"profile": "akd1000", "runtime": "akida"},
        **{f"tiny/rivc__k{k}-akd1000/seed0": {"bits": k, "profile": "akd1000-ptq",
                                              "runtime": "akida"} for k in (8, 16, 32)}}
    out = tmp_path / "bits"
    rivc("experiment", "bits", "--scale", "tiny", "--chip", "akida", "--tasks", "CartPole-v1",
         "--seeds", 0, "--workers", 1, "--out", out)
    cfg = json.loads((out / "tiny/rivc__k16-akd1000/seed0/config.json").read_text())
    assert (cfg["bits"], cfg["profile"], cfg["runtime"]) == (16, "akd1000-ptq", "akida")
    assert "tiny, akd1000: bits 4 ≈ 8 > 2 > 16 > 32" in (out / "report.md").read_text()
    assert (out / "bits-tiny.png").stat().st_size > 1000


def test_the_agreement_with_the_papers_neuron(tmp_path):
    specs = experiment_specs("agreement", scale="tiny", seeds=(0,), neuron="paper")
    assert specs and all(s.overrides == {"neuron": "paper"} for s in specs)
    with pytest.raises(ValueError, match="neuron must be one of"):
        experiment_specs("agreement", scale="tiny", seeds=(0,), neuron="lif")
    out = tmp_path / "paper"
    rivc("experiment", "agreement", "--scale", "tiny", "--seeds", 0, "--neuron", "paper",
         "--workers", 1, "--methods", "rivc", "--out", out)
    cfg = json.loads((out / "tiny/rivc/seed0/config.json").read_text())
    assert cfg["neuron"] == "paper"
