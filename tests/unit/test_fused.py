"""The compiled update step (rivc.learn.fused) computes the autograd step's θf bit for bit,
with its noise drawn inside the graph, and is kept in a cache."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

from rivc.learn import fused
from rivc.learn.config import preset
from rivc.learn.draws import NoiseFeed, UpdateDraws, noise_layout, step_noise
from rivc.learn.fused import (
    AUTO_MIN_STEPS,
    should_compile,
    step_function,
)
from rivc.learn.learners import _num_threads, fit_targets, n_minibatches
from rivc.learn.nets import cnn, mlp
from rivc.runtime.inputs import InputEncoding


def _fit(make, obs, actions, y, compile, epochs=2):
    torch.manual_seed(0)
    net = make()
    opt = torch.optim.Adam(net.parameters(), lr=3e-3, fused=True)
    loss, steps = fit_targets(net, opt, obs, actions, y, epochs=epochs, batch_size=32, seed=7,
                              compile=compile)
    return [p.detach().clone() for p in net.parameters()], loss, steps, opt


def _data(shape, n, n_actions, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = (torch.randint(0, 256, (n, *shape), generator=g).to(torch.uint8) if len(shape) == 3
           else torch.randn(n, *shape, generator=g) * 2)
    return obs, torch.randint(0, n_actions, (n,), generator=g), torch.randn(n, generator=g) * 3


CASES = {
    # odd widths, 3 bits, a constant input, and |D| = 1010: a short last minibatch (autograd)
    "mlp-3bit-bias": (lambda: mlp(5, (37, 29), 3, bits=3, inputs=InputEncoding(constant=True)),
                      (5,), 1010, 3),
    # the fp32 baselines: plain ReLU, float weights (FPNN-CVI, DRL2SNN)
    "mlp-fp32-relu": (lambda: mlp(4, (48, 48), 2, bits=32, activation="relu",
                                  inputs=InputEncoding(constant=True)), (4,), 640, 2),
    # camera frames, a padded convolution, 4 bits
    "cnn-4bit": (lambda: cnn((3, 24, 24), 4, convs=((4, 5, 2, 1), (8, 3, 2)), hidden=(16,),
                             bits=4, inputs=InputEncoding(scale=1 / 255)), (3, 24, 24), 320, 4),
}


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.filterwarnings("error:torch.compile of:RuntimeWarning")  # a failed compile fails
def test_compiled_step_gives_autograds_theta_bit_for_bit(case):
    make, shape, n, n_actions = CASES[case]
    obs, actions, y = _data(shape, n, n_actions)
    ref, loss_ref, steps_ref, opt_ref = _fit(make, obs, actions, y, "off")
    got, loss, steps, opt = _fit(make, obs, actions, y, "on")
    assert steps == steps_ref == 2 * n_minibatches(n, 32)
    for a, b in zip(ref, got):
        assert torch.equal(a, b), float((a - b).abs().max())
    assert loss == loss_ref
    # Adam's moments too: the run's optimizer.safetensors is the same file
    for p_ref, p in zip(opt_ref.param_groups[0]["params"], opt.param_groups[0]["params"]):
        for key in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(opt_ref.state[p_ref][key], opt.state[p][key])


def test_each_input_signature_gets_its_own_graph_and_torch_compile_is_the_fallback(
        monkeypatch):
    """The standalone graph has no guards of its own: a new batch size or another torch
    thread count (inductor writes it into the code) must build a new graph, a seen one must
    not, and where torch has no standalone_compile the step is torch.compile'd, with the
    same gradients."""
    net = mlp(4, (24,), 2, bits=4)
    params = list(net.parameters())

    def grads(fn, b, seed):
        obs, actions, y = _data((4,), b, 2, seed)
        draws = UpdateDraws(n=b, epochs=1, steps_per_epoch=1, seed=seed,
                            device=torch.device("cpu"))
        return fn(params, draws.key(), obs, actions, y)

    eager = step_function(net, compile=False)
    compiled = step_function(net, compile=True)
    built = []
    for b, seed, threads in ((32, 1, 2), (8, 2, 2), (32, 3, 2), (32, 5, 1), (8, 6, 2)):
        before = len(fused._COMPILED)
        with _num_threads(threads):
            (l0, g0), (l1, g1) = grads(eager, b, seed), grads(compiled, b, seed)
        built.append(len(fused._COMPILED) - before)
        assert g1[0].shape == params[0].shape and torch.equal(l0, l1)
        assert all(torch.equal(a, c) for a, c in zip(g0, g1))
    assert built == [1, 1, 0, 1, 0]

    calls = []
    real = torch.compile

    def spy(*a, **k):
        calls.append(k)
        return real(*a, **k)

    monkeypatch.delattr(torch._inductor, "standalone_compile")
    monkeypatch.setattr(torch, "compile", spy)
    fallback = step_function(net, compile=True)
    (l0, g0), (l1, g1) = grads(eager, 16, 4), grads(fallback, 16, 4)
    assert len(calls) == 1 and calls[0]["fullgraph"]
    assert all(torch.equal(a, c) for a, c in zip(g0, g1))


def test_one_step_gradients_match_autograd_with_quantized_inputs():
    """The akd1000 profile's quantized flat inputs go through the same prepare()."""
    net = mlp(4, (16,), 2, bits=4, inputs=InputEncoding(bounds=(2.4, 3.0, 0.21, 3.5)))
    obs, actions, y = _data((4,), 32, 2)
    key = UpdateDraws(n=32, epochs=1, steps_per_epoch=1, seed=3,
                      device=torch.device("cpu")).key()
    p = net(obs, noise=True, generator=NoiseFeed(step_noise(noise_layout(net), key)))
    p_sa = p.gather(1, actions[:, None]).squeeze(1)
    (0.5 * (y - p_sa).square().mean()).backward()
    d, grads = step_function(net, compile=False)(list(net.parameters()), key, obs, actions, y)
    assert torch.equal(d, (y - p_sa).detach())
    for param, g in zip(net.parameters(), grads):
        assert torch.equal(param.grad, g)


def test_compile_setting():
    assert should_compile("auto", AUTO_MIN_STEPS) and not should_compile("auto", AUTO_MIN_STEPS - 1)
    assert should_compile("on", 1) and not should_compile("off", 10**6)
    with pytest.raises(ValueError, match="compile must be one of"):
        should_compile("yes", 5)
    with pytest.raises(ValueError, match="compile must be one of .* got 'fast'"):
        preset("tiny", compile="fast")


def test_without_a_compiler_the_eager_step_runs_with_a_warning(tmp_path):
    """A machine without a working C++ compiler: one warning, then the same θf from autograd,
    and no second attempt in a later update."""
    code = """
import warnings, torch
from rivc.learn.nets import mlp
from rivc.learn.learners import fit_targets
torch.manual_seed(0)
obs, a, y = torch.randn(96, 4), torch.randint(0, 2, (96,)), torch.randn(96)
out = []
for compile in ("off", "on"):
    torch.manual_seed(0)
    net = mlp(4, (8,), 2, bits=4)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2, fused=True)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        fit_targets(net, opt, obs, a, y, epochs=2, batch_size=32, seed=1, compile=compile)
        if compile == "on":  # a second update does not try again (nor warn again)
            fit_targets(net, opt, obs, a, y, epochs=1, batch_size=32, seed=2, compile="on")
    if compile == "off":
        fit_targets(net, opt, obs, a, y, epochs=1, batch_size=32, seed=2, compile="off")
    out.append(([p.detach() for p in net.parameters()], [str(x.message) for x in w]))
same = all(torch.equal(p, q) for p, q in zip(out[0][0], out[1][0]))
mine = [m for m in out[1][1] if "update step failed" in m]
print(same, len(mine), len(out[0][1]))
"""
    env = {**os.environ, "CXX": str(tmp_path / "no-such-compiler"),
           "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "cache"),
           "RIVC_CACHE_DIR": str(tmp_path / "rivc-cache")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["True", "1", "0"], (r.stdout, r.stderr[-2000:])


def test_an_mlp_updates_on_one_thread_and_the_setting_comes_back(monkeypatch):
    """update_threads: one torch thread for a net without convolutions (its products are too
    small for two), torch's choice for a CNN, the user's number when given; fit_targets
    puts the process's setting back afterwards."""
    from rivc.learn import learners
    from rivc.learn.learners import update_threads

    cpu = torch.device("cpu")
    small = mlp(4, (8,), 2, bits=4)
    assert update_threads(small, None, cpu) == 1
    assert update_threads(small, 3, cpu) == 3
    assert update_threads(cnn((3, 24, 24), 2, convs=((4, 5, 2),), hidden=(8,), bits=4),
                          None, cpu) is None
    seen = []
    real = learners.td_loss
    monkeypatch.setattr(learners, "td_loss", lambda *a: seen.append(torch.get_num_threads())
                        or real(*a))
    was = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        obs, actions, y = _data((4,), 64, 2)
        opt = torch.optim.Adam(small.parameters(), lr=1e-3)
        fit_targets(small, opt, obs, actions, y, epochs=1, batch_size=32, seed=0, compile="off")
        assert seen == [1, 1] and torch.get_num_threads() == 2
        fit_targets(small, opt, obs, actions, y, epochs=1, batch_size=32, seed=0,
                    compile="off", threads=2)
        assert seen == [1, 1, 2, 2]
    finally:
        torch.set_num_threads(was)


def test_the_cache_folder_is_keyed_by_torch_and_the_cpu(monkeypatch, tmp_path):
    """RIVC_CACHE_DIR is the root; another torch version or CPU gets another folder; inductor's
    default cache folder counts as unset, the user's own is kept."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv("RIVC_CACHE_DIR", str(tmp_path))
    here = fused.cache_dir()
    assert here.parent == tmp_path / "compile" and torch.__version__ in here.name
    monkeypatch.setattr(torch, "__version__", "9.9.9")
    assert fused.cache_dir() != here
    monkeypatch.undo()
    monkeypatch.setenv("RIVC_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "NO_AVX")
    assert fused.cache_dir() != here
    monkeypatch.undo()
    monkeypatch.setenv("RIVC_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
    fused.use_cache_dir()
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(here / "inductor")
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "mine"))
    fused.use_cache_dir()
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path / "mine")


def test_elementwise_threads_setting(monkeypatch):
    from rivc.learn.fused import ELEMENTWISE_ENV, elementwise_threads

    monkeypatch.delenv(ELEMENTWISE_ENV, raising=False)
    assert elementwise_threads("3") == 3 and elementwise_threads("1") == 1
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0})
    assert elementwise_threads("auto") == 1
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2})
    assert elementwise_threads() == 2
    for bad in ("0", "two", "-1", "2.5"):
        with pytest.raises(ValueError, match=f"{ELEMENTWISE_ENV} must be auto or a whole"):
            elementwise_threads(bad)


@pytest.mark.filterwarnings("error:torch.compile of:RuntimeWarning")
def test_tanh_on_two_threads_keeps_theta_bit_for_bit(monkeypatch):
    """The CartPole MLP (FC2: 65 536 weights, two of ATen's 32 768-element grains, so two
    threads do split its tanh): compiled with tanh θf on two threads, on one, and eager give
    the same θf and Adam moments."""
    make = lambda: mlp(4, (256, 256), 2, bits=4)  # noqa: E731
    obs, actions, y = _data((4,), 320, 2)
    ref, loss_ref, _, opt_ref = _fit(make, obs, actions, y, "off")
    for threads in ("2", "1"):
        monkeypatch.setenv("RIVC_ELEMENTWISE_THREADS", threads)
        got, loss, _, opt = _fit(make, obs, actions, y, "on")
        assert all(torch.equal(a, b) for a, b in zip(ref, got)) and loss == loss_ref, threads
        for p_ref, p in zip(opt_ref.param_groups[0]["params"], opt.param_groups[0]["params"]):
            for key in ("exp_avg", "exp_avg_sq"):
                assert torch.equal(opt_ref.state[p_ref][key], opt.state[p][key])
