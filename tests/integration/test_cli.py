import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from rivc.learn.buffer import ReplayBuffer
from rivc.learn.config import preset
from rivc.learn.run import latest_checkpoint, read_metrics, resume, train
from rivc.runtime.snn import SNN

METRIC_KEYS = {"iteration", "reward_mean", "reward_std", "agreement", "loss", "collect_s",
               "convert_s", "update_s", "grad_steps", "samples"}


def test_train_writes_every_output_file(rivc, tmp_path):
    out = tmp_path / "run"
    proc = rivc("train", "--preset", "tiny", "--seed", "3", "--out", out)
    assert "iter   1/2" in proc.stdout and "iter   2/2" in proc.stdout
    assert "agree" in proc.stdout and "steps/s" in proc.stdout
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["preset"] == "tiny" and cfg["seed"] == 3 and cfg["bits"] == 4
    rows = read_metrics(out)
    assert [r["iteration"] for r in rows] == [0, 1]
    for r in rows:
        assert METRIC_KEYS <= set(r)
        assert 0 <= r["agreement"] <= 1 and r["samples"] > 0
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    snn = SNN.load(out / "snn_policy.safetensors")
    assert snn.neuron.name == "rate-exact" and snn.timesteps == 15
    ckpt = latest_checkpoint(out)
    assert ckpt.name == "iter_0001"
    theta = load_file(str(ckpt / "theta_f.safetensors"))
    assert [tuple(v.shape) for v in theta.values()] == [(32, 4), (32, 32), (2, 32)]
    assert (ckpt / "optimizer.safetensors").exists()
    assert len(ReplayBuffer.load(ckpt / "buffer.npz")) == sum(r["samples"] for r in rows)

    ev = rivc("eval", out, "--episodes", "3", "--json")
    res = json.loads(ev.stdout)
    assert len(res["snn"]["returns"]) == 3 and len(res["qnn"]["returns"]) == 3
    assert 0 <= res["agreement"] <= 1
    text = rivc("eval", out, "--episodes", "2").stdout
    assert "SNN policy: reward" in text and "agreement" in text
    # lockstep waves of 2 and one at a time: the same episodes, action for action
    one = rivc("eval", out, "--episodes", "3", "--json", "--envs", "1")
    two = rivc("eval", out, "--episodes", "3", "--json", "--envs", "2")
    assert json.loads(one.stdout)["snn"] == json.loads(two.stdout)["snn"] == res["snn"]
    assert json.loads(one.stdout)["states"] == res["states"]
    assert "SNN: 2/3 episodes" in two.stderr and "SNN: 3/3 episodes" in two.stderr


def test_cli_options_reach_the_config(rivc, tmp_path):
    out = tmp_path / "r"
    rivc("train", "--preset", "tiny", "--iterations", "1", "--bits", "2", "--neuron", "paper",
         "--hidden", "8", "8", "--out", out, "--quiet")
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["bits"], cfg["neuron"], cfg["hidden"], cfg["iterations"]) == (2, "paper",
                                                                             [8, 8], 1)
    snn = SNN.load(out / "snn_policy.safetensors")
    assert snn.neuron.name == "paper" and snn.timesteps == 3


def test_resume_continues_from_the_last_iteration(rivc, tmp_path):
    out = tmp_path / "run"
    rivc("train", "--preset", "tiny", "--iterations", "1", "--out", out)
    proc = rivc("train", "--resume", out, "--iterations", "3")
    assert "resuming" in proc.stdout and "iter   2/3" in proc.stdout
    assert "iter   1/3" not in proc.stdout
    assert [r["iteration"] for r in read_metrics(out)] == [0, 1, 2]
    assert latest_checkpoint(out).name == "iter_0002"


def test_resumed_run_equals_an_uninterrupted_one(tmp_path):
    cfg = preset("tiny", iterations=3)
    a = train(cfg, tmp_path / "a", progress=lambda s: None)
    train(cfg.replace(iterations=2), tmp_path / "b", progress=lambda s: None)
    # Simulate a crash after iteration 1 was logged but before its checkpoint was complete.
    b = tmp_path / "b"
    with open(b / "metrics.jsonl", "a") as f:
        f.write(json.dumps({**read_metrics(b)[-1], "iteration": 2}) + "\n")
    resume(b, iterations=3, progress=lambda s: None)
    wa = load_file(str(latest_checkpoint(a) / "theta_f.safetensors"))
    wb = load_file(str(latest_checkpoint(b) / "theta_f.safetensors"))
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    ra, rb = read_metrics(a), read_metrics(b)
    assert [r["reward_mean"] for r in ra] == [r["reward_mean"] for r in rb]
    assert [r["loss"] for r in ra] == [r["loss"] for r in rb]
    ba = ReplayBuffer.load(latest_checkpoint(a) / "buffer.npz").tensors()
    bb = ReplayBuffer.load(latest_checkpoint(b) / "buffer.npz").tensors()
    assert np.array_equal(ba["obs"].numpy(), bb["obs"].numpy())


@pytest.mark.parametrize("args,needle", [
    (["--bits", "0"], "bits must be in [1, 32], got 0"),
    (["--bits", "40"], "got 40"),
    (["--sigma", "0"], "sigma must be in (0, 1000], got 0.0"),
    (["--sigma", "2.5"], "sigma must be a whole number for the quantized methods, got 2.5"),
    (["--alpha", "1.5"], "alpha must be in [0, 1], got 1.5"),
    (["--beta", "-1"], "beta must be in (0, 10000], got -1.0"),
    (["--beta", "1e308"], "beta must be in (0, 10000], got 1e+308"),
    (["--timesteps", "1e12"], "expected an integer, got '1e12'"),
    (["--timesteps", "100000"], "timesteps must be in [1, 4095], got 100000"),
    (["--epochs", "1000000000000"], "epochs must be in [1, 10^6], got 1000000000000"),
    (["--device", "cuda:99"], "device cuda:99 is not available"),
    (["--seed", "-1"], "seed must be in [0, 2^63 − 1], got -1"),
    (["--preset", "huge"], "unknown preset 'huge'"),
    (["--neuron", "lif"], "neuron must be one of ('paper', 'rate-exact'), got 'lif'"),
])
def test_bad_values_exit_nonzero_naming_the_value(rivc, tmp_path, args, needle):
    proc = rivc("train", *args, "--out", tmp_path / "x", check=False)
    assert proc.returncode != 0
    assert needle in proc.stderr
    assert not (tmp_path / "x" / "config.json").exists()


def test_unwritable_output_directory(rivc, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    proc = rivc("train", "--preset", "tiny", "--out", blocker / "run", check=False)
    assert proc.returncode != 0
    assert "is not writable" in proc.stderr and str(blocker / "run") in proc.stderr


def test_existing_run_is_not_overwritten(rivc, tmp_path):
    out = tmp_path / "run"
    rivc("train", "--preset", "tiny", "--iterations", "1", "--out", out, "--quiet")
    before = (out / "metrics.jsonl").read_text()
    proc = rivc("train", "--preset", "tiny", "--out", out, check=False)
    assert proc.returncode != 0 and "already holds a run" in proc.stderr
    assert (out / "metrics.jsonl").read_text() == before


def test_eval_of_a_folder_without_a_run(rivc, tmp_path):
    proc = rivc("eval", tmp_path, check=False)
    assert proc.returncode != 0 and "not a run directory" in proc.stderr


def test_resume_falls_back_past_a_damaged_checkpoint(rivc, tmp_path):
    out = tmp_path / "run"
    rivc("train", "--preset", "tiny", "--iterations", "2", "--out", out, "--quiet")
    newest = latest_checkpoint(out)
    (newest / "theta_f.safetensors").write_bytes(b"\x00" * 10)  # truncated
    proc = rivc("train", "--resume", out, "--iterations", "3")
    assert "checkpoint iter_0001 is damaged, trying an older one" in proc.stdout
    assert [r["iteration"] for r in read_metrics(out)] == [0, 1, 2]


def test_resume_never_rewrites_metrics_from_bad_state(rivc, tmp_path):
    out = tmp_path / "run"
    rivc("train", "--preset", "tiny", "--iterations", "2", "--out", out, "--quiet")
    before = (out / "metrics.jsonl").read_text()
    for ckpt in (out / "checkpoints").glob("iter_*"):
        (ckpt / "state.json").write_text('{"iteration": -5}')
    proc = rivc("train", "--resume", out, "--iterations", "3", check=False)
    assert proc.returncode != 0 and "no intact checkpoint" in proc.stderr
    assert (out / "metrics.jsonl").read_text() == before


def test_a_torn_metrics_line_is_repaired_on_resume(rivc, tmp_path):
    out = tmp_path / "run"
    rivc("train", "--preset", "tiny", "--iterations", "2", "--out", out, "--quiet")
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"iteration": 2, "rew')
    rivc("train", "--resume", out, "--iterations", "3", "--quiet")
    assert [r["iteration"] for r in read_metrics(out)] == [0, 1, 2]
    (out / "metrics.jsonl").write_text('{"iteration": 0}\nnot json\n{"iteration": 1}\n')
    proc = rivc("train", "--resume", out, "--iterations", "4", check=False)
    assert proc.returncode != 0 and "metrics.jsonl: line 2" in proc.stderr


def test_a_second_run_loads_the_compiled_update_step(rivc, tmp_path, monkeypatch):
    """The first run compiles the update step (and says so) into rivc's cache; a second run
    of the same config on this machine finds it, says so, writes nothing new into the
    cache, and is the same run."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("RIVC_CACHE_DIR", str(cache))
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    args = ("train", "--preset", "tiny", "--iterations", "1", "--compile", "on", "--seed", "4")
    first = rivc(*args, "--out", tmp_path / "a", timeout=900)
    assert "compiling the update step, once" in first.stdout, first.stdout
    assert "steps/s, while the update step compiled)" in first.stdout, first.stdout
    steps = sorted((cache / "compile").rglob("update-step-*.bin"))
    assert len(steps) == 1
    before = {p: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()}
    second = rivc(*args, "--out", tmp_path / "b", timeout=900)
    assert "update step: compiled before, loading it from" in second.stdout, second.stdout
    assert "compiling the update step" not in second.stdout
    assert "while the update step compiled" not in second.stdout
    after = {p: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()}
    assert sorted(after) == sorted(before) and after[steps[0]] == before[steps[0]]
    a, b = (load_file(str(latest_checkpoint(tmp_path / r) / "theta_f.safetensors"))
            for r in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)


HELP_PROBE = """
import sys
from rivc.cli import main
try:
    main(sys.argv[1:])
except SystemExit:
    pass
heavy = sorted(m for m in ("torch", "matplotlib", "scipy", "akida") if m in sys.modules)
print("HEAVY", ",".join(heavy))
"""


def _help_commands():
    from rivc.cli import COMMANDS

    cmds = [[name, "--help"] for name in COMMANDS]
    from rivc.experiments.suites import EXPERIMENTS

    cmds += [["experiment", e, "--help"] for e in EXPERIMENTS]
    cmds += [["deploy", "check", "--help"], ["deploy", "report", "--help"],
             ["robot", "check", "--help"]]
    return cmds


@pytest.mark.parametrize("argv", _help_commands(), ids=" ".join)
def test_help_imports_no_pytorch(argv):
    """``--help`` of every command prints without importing PyTorch (or the figures' and
    statistics' libraries, or a chip's engine): it is the first thing a user runs."""
    proc = subprocess.run([sys.executable, "-c", HELP_PROBE, *argv], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "usage: rivc" in proc.stdout, proc.stdout[:500]
    assert proc.stdout.splitlines()[-1] == "HEAVY ", proc.stdout[-300:]
