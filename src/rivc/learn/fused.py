"""The update step as one compiled graph (docs/performance.md, "Update step").

One gradient step of :func:`rivc.learn.learners.fit_targets` is: the noise ``r`` of every
quantized weight (:func:`rivc.learn.draws.uniform_noise`), ``Q_noisy(W_l)`` for every layer
(Eq. 12–14), ``P(s, ·)``, the TD loss ``½(y − P(s, a))²`` (Eq. 15), its gradient, and Adam.
Eager PyTorch runs that as about 500 ATen calls of a few microseconds each on tensors of a
few thousand values: the step is dispatch-bound. Here the noise, the forward and the backward
passes are written out as one function of (θf, tanh θf, the step's noise key, minibatch),
traced once per input signature and compiled by inductor (a few fused C++ kernels on the CPU,
Triton on a GPU); Adam stays torch's fused Adam kernel (:class:`DirectAdam`) and the matrix
products stay the BLAS calls eager autograd makes. A compiled step is saved under
:func:`cache_dir` and loaded by later processes on the same machine and torch version.

**Same numbers.** Every operation that rounds is the one the eager path (autograd through
:class:`rivc.learn.quant._QuantizeWeight` and :class:`rivc.learn.quant._ReLUQ`) performs, in
the same order and precision:

- the noise is integer arithmetic and one exact conversion, the same in both paths;
- the noisy level ``n·u = t·c + r + (n−1)/2``, ``c = n/(2m)``, is three rounded float32
  operations in both paths (no fused multiply-add, which ATen's CPU ``add_(t, alpha=c)``
  would use on AVX2/AVX-512 only);
- the max term's ``Σ g·t`` is a float64 sum in both paths (its order then does not matter to
  float32), the scalar ``−Σ/(m²)/count`` in float64 as Python computes it;
- matrix products and convolutions are the calls autograd makes, with the same layouts
  (``grad_W = (x^T · g)^T``, ``aten.convolution_backward`` with the same output mask).

:func:`step_function` returns the compiled step or, with ``compile=False``, the same
function run eagerly; tests check θf after an epoch equal to the autograd path bit for bit.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import torch
from torch import Tensor

from rivc.learn.draws import KEY_WORDS, noise_layout, uniform_noise
from rivc.learn.nets import QNet
from rivc.learn.quant import FLOAT_BITS, QConv2d, grid_steps
from rivc.runtime.compile_setting import AUTO_MIN_STEPS
from rivc.runtime.kernels import check_setting, warn_failed


def should_compile(setting: str, steps: int) -> bool:
    """Whether an update of ``steps`` gradient steps runs compiled under ``setting``."""
    check_setting(setting)
    return setting == "on" or (setting == "auto" and steps >= AUTO_MIN_STEPS)


# ------------------------------------------------------------------------------ the step


def _layer_plan(qnet: QNet) -> tuple[tuple, ...]:
    """Per layer: (is_conv, n or None for float weights, stride, padding, flatten before)."""
    plan, after_conv = [], False
    for layer in qnet.layers:
        conv = isinstance(layer, QConv2d)
        n = None if layer.bits >= FLOAT_BITS else grid_steps(layer.bits)
        plan.append((conv, n, getattr(layer, "stride", 1), getattr(layer, "padding", 0),
                     after_conv and not conv))
        after_conv = conv
    return tuple(plan)


def _quantize(t: Tensor, r: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """``(Q, m, c)``: Q(w) from ``t = tanh w`` with noise ``r`` (Eq. 13), ``m = max|t|`` and
    the scale ``c = n/(2m)``."""
    m = torch.clamp_min(t.abs().amax(), torch.finfo(t.dtype).tiny)
    c = (n / (2 * m.double())).float()  # Python's n/(2m) in double, rounded to float32
    nu = t * c + r + (n - 1) / 2  # three rounded operations, as in rivc.learn.quant._noisy_integers
    j = torch.round(nu).clamp(0, n)
    return (2 * j - n) / n, m, c


def _quantize_backward(g: Tensor, t: Tensor, m: Tensor) -> tuple[Tensor, Tensor]:
    """dL/dw from dL/dQ (:class:`rivc.learn.quant._QuantizeWeight`'s backward), and the max
    term's scalar ``gm``."""
    gt = g / m
    s = (g.double() * t.double()).sum()
    at_max = t.abs() == m
    count = torch.clamp_min(at_max.sum(), 1)
    gm = ((-s) / (m.double() * m.double()) / count.double()).float()
    gt = gt + torch.sign(t) * at_max * gm
    return gt * (1 - t * t), gm


def _activate(z: Tensor, act: tuple) -> tuple[Tensor, Tensor]:
    """The hidden activation of ``z`` and the mask its backward pass uses."""
    relu, n_act, sigma = act
    if relu:
        x = torch.relu(z)
        return x, x > 0
    inside = (z >= 0) & (z <= 1)
    if n_act is None:
        return sigma * z.clamp(0.0, 1.0), inside
    return torch.round(z.clamp(0.0, 1.0) * n_act) * (sigma / n_act), inside


def _forward(qs, plan, x, act):
    """P and what the backward pass needs: each layer's input, activation mask, input shape."""
    inputs, masks, shapes = [], [], []
    last = len(plan) - 1
    for i, (q, (conv, _, stride, pad, flat)) in enumerate(zip(qs, plan)):
        shapes.append(x.shape)
        if flat:
            x = x.flatten(1)
        inputs.append(x)
        z = (torch.nn.functional.conv2d(x, q, stride=stride, padding=pad) if conv
             else torch.nn.functional.linear(x, q))
        if i < last:
            x, mask = _activate(z, act)
            masks.append(mask)
    return z, inputs, masks, shapes


def _backward(gz, qs, saved, fwd, plan, act, scalars: list[Tensor]) -> list[Tensor]:
    """dL/dθf of every layer from dL/dP, as autograd computes it (each quantized layer's
    ``gm`` appended to ``scalars``)."""
    _, inputs, masks, shapes = fwd
    relu, _, sigma = act
    grads: list[Tensor] = [None] * len(plan)  # type: ignore[list-item]
    for i in range(len(plan) - 1, -1, -1):
        conv, _, stride, pad, flat = plan[i]
        x, q = inputs[i], qs[i]
        need_input = i > 0
        if conv:
            gx, gq, _ = torch.ops.aten.convolution_backward(
                gz, x, q, None, [stride, stride], [pad, pad], [1, 1], False, [0, 0], 1,
                [need_input, True, False])
        else:
            gq = gz.t().mm(x)  # = autograd's (x^T·g)^T, bit for bit (tests check)
            gx = gz.mm(q) if need_input else None
        if saved[i] is None:
            g = gq
        else:
            g, gm = _quantize_backward(gq, *saved[i])
            scalars.append(gm)
        grads[i] = g.contiguous()  # the layout autograd gives a parameter's grad
        if need_input:
            if flat:
                gx = gx.reshape(shapes[i])
            gz = torch.where(masks[i - 1], gx if relu else gx * sigma, 0.0)
    return grads


def _make_step(qnet: QNet) -> Callable:
    plan = _layer_plan(qnet)
    act = (qnet.activation == "relu", None if qnet.bits >= FLOAT_BITS else grid_steps(qnet.bits),
           qnet.sigma)
    prepare = qnet.prepare
    layout = iter(noise_layout(qnet))
    offsets = [None if n is None else next(layout)[1] for _, n, *_r in plan]

    def step(ws: list[Tensor], ts: list[Tensor | None], key: Tensor, obs: Tensor,
             actions: Tensor, y: Tensor) -> tuple[Tensor, list[Tensor], list[Tensor]]:
        qs, saved, scalars = [], [], []
        for w, t, at, (_, n, *_rest) in zip(ws, ts, offsets, plan):
            if n is None:
                qs.append(w)
                saved.append(None)
            else:  # the noise r of Eq. 13, drawn here (rivc.learn.draws)
                q, m, c = _quantize(t, uniform_noise(key, at, t.shape), n)
                qs.append(q)
                scalars.append(c)
                saved.append((t, m))
        fwd = _forward(qs, plan, prepare(obs), act)
        p_sa = fwd[0].gather(1, actions[:, None]).squeeze(1)
        d = y - p_sa
        # dL/dP of ½·mean((y − P(s, a))²), in autograd's order of operations
        g_psa = -((0.5 / len(y)) * (2 * d))
        gz = torch.zeros_like(fwd[0]).scatter_add(1, actions[:, None], g_psa[:, None])
        grads = _backward(gz, qs, saved, fwd, plan, act, scalars)
        # the per-layer scalars (c, gm) are returned too: an output is stored once, where
        # inductor would otherwise recompute it (two float64 divisions) in every iteration
        # of the loop over the layer's weights
        return d, grads, scalars

    return step


def step_function(qnet: QNet, *, compile: bool) -> Callable:
    """The update step of ``qnet``: ``(θf list, key, obs, actions, y) → (y − P(s, a),
    dL/dθf list)``, compiled when ``compile`` (built, or loaded from the cache, on the first
    call). ``key`` is the step's noise key (:meth:`rivc.learn.draws.UpdateDraws.key`).

    ``tanh(W)`` is computed by ATen outside the compiled graph: inductor's vectorized tanh
    differs from ATen's in the last bit for about 1% of inputs, and Q and its gradient start
    from it.
    """
    plan = _layer_plan(qnet)
    compiled = _Compiled(qnet) if compile else None
    eager = torch.no_grad()(_make_step(qnet))

    @torch.no_grad()
    def run(ws, key, obs, actions, y):
        ts = [None if n is None else torch.tanh(w) for w, (_, n, *_r) in zip(ws, plan)]
        if compiled is None:
            return eager(ws, ts, key, obs, actions, y)[:2]
        args = _flat_args(ws, ts, key, obs, actions, y)
        fn = compiled.artifact(args, wait=True)
        if fn is None:
            raise RuntimeError("compiling this update step failed earlier in this process")
        out = fn(*args)
        return out[0], list(out[1:1 + len(ws)])

    return run


def _flat_args(ws, ts, key, obs, actions, y) -> list[Tensor]:
    """The compiled step's flat arguments: θf of every layer, tanh(θf) of each quantized
    layer, the key, obs, actions, y."""
    return [*ws, *(t for t in ts if t is not None), key, obs, actions, y]


def _signature(tensors, threads: int | None = None) -> tuple:
    """What a compiled step is specialized to: each input's shape, strides, dtype and device,
    and the process state inductor bakes into its code (the torch thread count — ``threads``,
    else this process's — which fixes the generated OpenMP regions and scratch sizes;
    deterministic algorithms; the default dtype): what TorchDynamo's guards would check."""
    state = (threads or torch.get_num_threads(), torch.are_deterministic_algorithms_enabled(),
             torch.get_default_dtype())
    return (state, *((tuple(t.shape), t.stride(), t.dtype, t.device) for t in tensors))


# ------------------------------------------------------------------------- compiled, cached

CACHE_ENV = "RIVC_CACHE_DIR"
"""Environment variable naming rivc's cache folder (default: the user cache folder's
``rivc``, i.e. ``$XDG_CACHE_HOME/rivc`` or ``~/.cache/rivc``)."""

_COMPILED: dict = {}  # (structure, signature) → artifact, this process's
_PENDING: dict = {}  # (structure, signature) → the thread building it
_FAILED: set = set()  # (structure, signature) whose build failed: not tried again
_LOCK = threading.Lock()


def machine_tag() -> str:
    """A short hash of what a compiled artifact is only valid for: the torch version, the CPU
    (model name and flags from /proc/cpuinfo, torch's vector ISA) and the Python version."""
    cpu = ""
    with contextlib.suppress(OSError):
        text = Path("/proc/cpuinfo").read_text()
        cpu = "".join(ln for ln in text.splitlines(keepends=True)
                      if ln.startswith(("model name", "flags")))[:4096]
    parts = (torch.__version__, platform.machine(), platform.python_version(), cpu,
             torch.backends.cpu.get_cpu_capability())
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:16]


def cache_dir() -> Path:
    """The folder of compiled update steps for this torch version and CPU
    (``$RIVC_CACHE_DIR/compile/torch-<version>-<machine tag>``). Inductor's own caches go
    to its ``inductor`` subfolder unless ``TORCHINDUCTOR_CACHE_DIR`` is set."""
    root = os.environ.get(CACHE_ENV) or Path(
        os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rivc"
    return Path(root) / "compile" / f"torch-{torch.__version__}-{machine_tag()}"


def use_cache_dir() -> None:
    """Point inductor's caches at ``cache_dir()/inductor`` for this process, unless the user
    set ``TORCHINDUCTOR_CACHE_DIR`` (importing inductor sets it to its default, a folder in
    /tmp shared by every torch version, which counts as unset)."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    now = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if now and os.path.abspath(now) != os.path.abspath(default_cache_dir()):
        return
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(cache_dir() / "inductor")
    with contextlib.suppress(Exception):  # paths inductor keeps in memory
        from torch._inductor.utils import clear_caches

        clear_caches()


def _code_digest() -> str:
    """A hash of the code the graph is traced from (a changed rivc recompiles)."""
    from rivc.learn import draws, nets, quant

    h = hashlib.sha256()
    for mod in (sys.modules[__name__], draws, nets, quant):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()[:16]


class _Compiled:
    """The step of ``qnet`` compiled ahead for the shapes it meets, and kept on disk.

    The step is traced to one ATen graph (``make_fx``) per input signature (shapes, strides,
    dtypes, devices, :func:`_signature`) and compiled by inductor as a standalone artifact
    (``torch._inductor.standalone_compile``), saved under :func:`cache_dir` so that a later
    process on this machine loads it instead of compiling. Calling the artifact skips
    TorchDynamo's frame evaluation and guards, about 70 µs of a step on the CartPole MLP: the
    signature check is the guard, exact because this graph has no other inputs and the
    process state it depends on is part of the signature. Where that API is missing (other
    torch versions) the step goes through ``torch.compile`` (inductor's caches still apply).
    """

    def __init__(self, qnet: QNet) -> None:
        plan = _layer_plan(qnet)
        self.fn = _make_step(qnet)
        self.base = (plan, qnet.activation, qnet.bits, qnet.sigma, qnet.inputs)
        self.quantized = [n is not None for _, n, *_r in plan]
        self.last: tuple | None = None  # (signature, artifact) of the last call

    def _flat(self, *args):
        """The step on :func:`_flat_args`' list."""
        L, q = len(self.quantized), sum(self.quantized)
        held = iter(args[L:L + q])
        ts = [next(held) if k else None for k in self.quantized]
        d, grads, scalars = self.fn(list(args[:L]), ts, *args[L + q:])
        return (d, *grads, *scalars)

    def path(self, sig: tuple) -> Path:
        key = repr((self.base, sig, _code_digest()))
        return cache_dir() / f"update-step-{hashlib.sha256(key.encode()).hexdigest()[:24]}.bin"

    def cached(self, args: list[Tensor], threads: int | None = None) -> bool:
        """Whether the step for ``args`` is on disk already (a later call only loads it)."""
        return self.path(_signature(args, threads)).exists()

    def _build(self, args: list[Tensor], sig: tuple) -> Callable:
        from rivc.runtime.kernels import COMPILE_LOCK
        from rivc.runtime.tracing import building

        # never beside a simulation kernel's compile (another thread); the QNets the other
        # threads call meanwhile keep out of this thread's tracer (rivc.runtime.tracing)
        with COMPILE_LOCK, building():
            return self._build_unlocked(args, sig)

    def _build_unlocked(self, args: list[Tensor], sig: tuple) -> Callable:
        # layout_optimization off: convolutions keep eager's memory format (and its oneDNN
        # algorithm, so the same rounding); cpp.threads: the signature's thread count
        patches = {"layout_optimization": False, "cpp.threads": sig[0][0]}
        standalone = getattr(torch._inductor, "standalone_compile", None)
        if standalone is None:
            return torch.compile(torch.no_grad()(self._flat), dynamic=False, fullgraph=True,
                                 options=patches)
        path = self.path(sig)
        with contextlib.suppress(Exception):  # a damaged or foreign file: compile again
            if path.exists():
                return torch._inductor.CompiledArtifact.load(path=str(path), format="binary")
        from torch.fx.experimental.proxy_tensor import make_fx

        with torch.no_grad():
            gm = make_fx(self._flat)(*args)
        art = standalone(gm, args, dynamic_shapes="from_example_inputs",
                         options={"config_patches": patches})
        _save(art, path)
        return art

    def artifact(self, args: list[Tensor], *, wait: bool, threads: int | None = None
                 ) -> Callable | None:
        """The compiled step for ``args`` (built here, or loaded, when ``wait``); ``None``
        while another thread builds it, when not ``wait`` and nobody does, or when its build
        failed before in this process (which warned then)."""
        sig = _signature(args, threads)
        if self.last is not None and self.last[0] == sig:
            return self.last[1]
        key = (self.base, sig)
        with _LOCK:
            pending = _PENDING.get(key)
        if pending is not None:
            if not wait:
                return None
            pending.join()
        if key not in _COMPILED:
            if not wait or key in _FAILED:
                return None
            try:
                _COMPILED[key] = self._build(args, sig)
            except Exception:
                _FAILED.add(key)
                raise
        self.last = (sig, _COMPILED[key])
        return self.last[1]

    def build_ahead(self, args: list[Tensor], threads: int | None,
                    on_error: Callable[[Exception], None]) -> threading.Thread | None:
        """Build (or load) the step for ``args`` on a background thread; ``None`` when it
        exists already in this process or is being built."""
        sig = _signature(args, threads)
        key = (self.base, sig)
        with _LOCK:
            if key in _COMPILED or key in _PENDING or key in _FAILED:
                return None

            def work():
                try:
                    _COMPILED[key] = self._build(args, sig)
                except Exception as err:  # no C++ compiler, an unsupported backend
                    _FAILED.add(key)
                    on_error(err)
                finally:
                    with _LOCK:
                        del _PENDING[key]

            thread = _PENDING[key] = threading.Thread(target=work, daemon=True,
                                                      name="rivc-compile")
        thread.start()
        return thread


def _save(art, path: Path) -> None:
    """Write a compiled artifact to ``path`` atomically; a failure only costs a recompile
    in the next process."""
    with contextlib.suppress(Exception):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        art.save(path=str(tmp), format="binary")
        os.replace(tmp, path)


class DirectAdam:
    """``opt.step()`` of a fused ``torch.optim.Adam`` with one parameter group, as its two
    kernel calls (``_foreach_add_`` on the steps, ``_fused_adam_``) on the optimizer's own
    state: the same arithmetic and state, without ``Optimizer.step``'s Python (hooks,
    grouping, checks: about 0.1 ms a step on the CPU). Built after the optimizer's state
    exists (its first ``step()``); :meth:`usable` says whether ``opt`` qualifies."""

    def __init__(self, opt: torch.optim.Optimizer) -> None:
        (group,) = opt.param_groups
        self.params = list(group["params"])
        st = [opt.state[p] for p in self.params]
        self.exp_avgs = [s["exp_avg"] for s in st]
        self.exp_avg_sqs = [s["exp_avg_sq"] for s in st]
        self.steps = [s["step"] for s in st]
        self.kw = dict(amsgrad=False, lr=group["lr"], beta1=group["betas"][0],
                       beta2=group["betas"][1], weight_decay=group["weight_decay"],
                       eps=group["eps"], maximize=False, grad_scale=None, found_inf=None)

    @staticmethod
    def usable(opt: torch.optim.Optimizer) -> bool:
        if type(opt) is not torch.optim.Adam or len(opt.param_groups) != 1:
            return False
        g = opt.param_groups[0]
        ready = all(p in opt.state and "exp_avg" in opt.state[p] for p in g["params"])
        return (ready and g.get("fused") is True and not g["amsgrad"] and not g["maximize"]
                and not g.get("decoupled_weight_decay", False) and not g["differentiable"]
                and not isinstance(g["lr"], Tensor)
                and not (opt._optimizer_step_pre_hooks or opt._optimizer_step_post_hooks))

    def step(self, grads: list[Tensor]) -> None:
        torch._foreach_add_(self.steps, 1)
        torch._fused_adam_(self.params, grads, self.exp_avgs, self.exp_avg_sqs, [],
                           self.steps, **self.kw)


ELEMENTWISE_ENV = "RIVC_ELEMENTWISE_THREADS"
"""Environment variable read by :func:`elementwise_threads` (``auto`` when unset)."""


def elementwise_threads(setting: str | None = None) -> int:
    """Torch threads for ``tanh θf``, the elementwise ATen call before the graph of a compiled
    step that runs on one thread, under ``setting`` (default :data:`ELEMENTWISE_ENV`, else
    ``auto``): ``auto`` is 2 where this process may use two cores or more, else 1; a whole
    number is that many.

    An elementwise result does not depend on how the elements are split among threads, so θf
    is the same bit for bit; the graph (its matrix products) keeps its one thread. Only the
    calling thread flushes denormals (:func:`flush_denormals`), so the split is only for
    ``tanh``, whose inputs are weights written by Adam on the flushed thread (never denormal);
    Adam, whose moments do reach the denormal range, stays on one thread. Why: on an AVX2 CPU
    ATen's float32 ``tanh`` costs about 20× a multiplication, a fifth of the CartPole MLP's
    compiled step (docs/performance.md), while the update leaves the second core idle."""
    setting = setting or os.environ.get(ELEMENTWISE_ENV) or "auto"
    if setting == "auto":
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
        return 2 if cores >= 2 else 1
    if not setting.isdigit() or not 1 <= int(setting) <= 1024:
        raise ValueError(f"{ELEMENTWISE_ENV} must be auto or a whole number in [1, 1024], "
                         f"got {setting!r}")
    return int(setting)


@contextlib.contextmanager
def num_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` for the block (unchanged when ``None`` or
    already ``n``). Not for blocks that start threads: in torch's OpenMP build the setting is
    also the default of threads not yet started, and the restore reaches only this one."""
    was = torch.get_num_threads()
    if n is None or n == was:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(was)


def _spread(n: int):
    """``n`` torch threads for the block when the step runs on one (else unchanged)."""
    return num_threads(n if n > 1 and torch.get_num_threads() == 1 else None)


class CompiledUpdate:
    """One update step of ``qnet`` with ``opt``: the compiled forward and backward, then Adam
    (:class:`DirectAdam` where it applies, else ``opt.step()``).

    Calling it returns ``y − P(s, a)`` of the minibatch, or ``None`` when the compiled step is
    not there: compilation failed (after one warning), or, unless ``wait``, it is still being
    built on another thread (:meth:`start`). The caller then runs the eager step, which
    computes the same θf, so when the compiled step takes over does not change the run. One
    instance serves the full minibatches of one update (one input signature, checked until
    the compiled step is found).
    """

    def __init__(self, qnet: QNet, opt: torch.optim.Optimizer, *, wait: bool,
                 spread: int | None = None) -> None:
        self.compiled = _Compiled(qnet)
        self.plan = _layer_plan(qnet)
        self.opt, self.params = opt, list(qnet.parameters())
        self.wait = wait
        self.fn: Callable | None = None  # the artifact, once found
        self.adam: DirectAdam | None = None
        self.failed = False
        on_cpu = self.params[0].device.type == "cpu"
        # threads for tanh θf (elementwise_threads unless given)
        self.spread = 1 if not on_cpu else spread if spread is not None else elementwise_threads()

    def example(self, batch_size: int, obs_shape: tuple, obs_dtype: torch.dtype
                ) -> list[Tensor]:
        """Arguments with the signature of a minibatch of ``batch_size`` observations."""
        dev = self.params[0].device
        ws = [p.detach().clone() for p in self.params]
        ts = [torch.tanh(w) for w, (_, n, *_r) in zip(ws, self.plan) if n is not None]
        key = torch.zeros((2, KEY_WORDS), dtype=torch.int32, device=dev)[1]
        obs = torch.zeros((batch_size, *obs_shape), dtype=obs_dtype, device=dev)
        actions = torch.zeros(batch_size, dtype=torch.int64, device=dev)
        return [*ws, *ts, key, obs, actions, torch.zeros(batch_size, device=dev)]

    def start(self, args: list[Tensor], threads: int | None) -> threading.Thread | None:
        """Build (or load from the cache) the step for ``args`` in the background."""
        return self.compiled.build_ahead(args, threads, self._fail)

    def _fail(self, err: Exception) -> None:
        warn_failed("the update step", err)
        self.failed = True

    def __call__(self, key, obs, actions, y) -> Tensor | None:
        if self.failed:
            return None
        with torch.no_grad():
            with _spread(self.spread):
                ts = [torch.tanh(w) for w, (_, n, *_r) in zip(self.params, self.plan)
                      if n is not None]
            args = [*self.params, *ts, key, obs, actions, y]
            try:
                # the signature is checked until the artifact is found: an instance serves
                # one update, whose full minibatches all have the first one's signature
                fn = self.fn or self.compiled.artifact(args, wait=self.wait)
                self.fn = fn
                out = None if fn is None else fn(*args)
            except Exception as err:  # no C++ compiler, an unsupported backend
                self._fail(err)
                return None
        if out is None:
            return None
        # Adam stays on this thread: the only one whose denormals are flushed
        # (flush_denormals), so that no weight tanh reads is ever a denormal
        self._adam(list(out[1:1 + len(self.params)]))
        return out[0]

    def _adam(self, grads: list[Tensor]) -> None:
        if self.adam is None and DirectAdam.usable(self.opt):
            self.adam = DirectAdam(self.opt)
        if self.adam is not None:
            self.adam.step(grads)
            return
        for p, g in zip(self.params, grads):
            p.grad = g
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)


@contextlib.contextmanager
def flush_denormals() -> Iterator[None]:
    """Flush float32 denormals to zero on this thread for the block (x86 FTZ/DAZ).

    Adam's first moment of a weight whose gradient is exactly zero (a dead unit) decays by β1
    every step and reaches the denormal range after ~800 steps, where each arithmetic operation
    costs ~100 cycles. Flushing changes θf only where an update ``lr·m̂/(√v̂ + ε)`` of a
    denormal moment would be visible, i.e. for weights below ~1e-27 in magnitude.
    """
    was = torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if was:
            torch.set_flush_denormal(False)
