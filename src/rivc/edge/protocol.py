"""The learner ↔ edge message schema (version 1), its encoding and its validation.

Every message is one msgpack map with ``v`` (schema version) and ``type``; arrays travel as
``{"dtype": str, "shape": [int, ...], "data": bytes}`` (raw little-endian buffers). Nothing is
ever unpickled. Types:

- ``hello`` (edge): ``edge_id``, ``capabilities`` (``obs_shape``, ``obs_dtype``,
  ``n_actions``, ``runtimes``)
- ``welcome`` (learner): ``max_transitions``
- ``ready`` (edge): ``edge_id``, ``have_version``
- ``assign`` (learner): ``version``, ``policy_hash``, ``episode_ids``, ``episode_seeds``
- ``wait`` (learner): ``seconds``
- ``get_policy`` (edge): ``version``
- ``policy`` (learner): ``version``, ``hash``, ``runtime``, ``artifact`` (bytes), ``beta``
- ``samples`` (edge): ``edge_id``, ``version``, ``seq``, ``episode_ids``, ``returns``,
  ``lengths`` and the arrays ``obs``, ``actions``, ``rewards``, ``next_obs``, ``terminated``,
  ``truncated``
- ``ack`` (learner): ``seq``, ``duplicate``
- ``error`` (learner): ``code``, ``message``

:func:`decode` turns any byte string into a message dict or raises :class:`ProtocolError`
(with a machine-readable ``code``), never anything else; :func:`validate_samples` checks a
``samples`` message against the task's spaces before anything reaches the replay buffer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack
import numpy as np

from rivc.data.buffer import Transitions

SCHEMA_VERSION = 1
MESSAGE_TYPES = frozenset({"hello", "welcome", "ready", "assign", "wait", "get_policy", "policy",
                           "samples", "ack", "error"})
ARRAY_DTYPES = frozenset({"float32", "float64", "uint8", "int64", "int32", "bool"})
MAX_FRAME_BYTES = 256 * 2**20
"""Frames larger than this are refused before decoding (the policy of the paper's CNN is
~1 MB; a CartPole sample batch of 1000 transitions ~40 kB)."""


class ProtocolError(ValueError):
    """A message that is not valid; ``code`` says why (for metrics and the error reply)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code


def encode(msg: dict) -> bytes:
    """``msg`` with ``v`` set, as msgpack bytes."""
    if msg.get("type") not in MESSAGE_TYPES:
        raise ProtocolError("unknown_type", f"cannot encode message type {msg.get('type')!r}")
    return msgpack.packb({"v": SCHEMA_VERSION, **msg}, use_bin_type=True)


def decode(frame: bytes, *, max_bytes: int = MAX_FRAME_BYTES) -> dict:
    """Parse one frame; :class:`ProtocolError` for anything malformed."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise ProtocolError("malformed", f"frame must be bytes, got {type(frame).__name__}")
    if len(frame) > max_bytes:
        raise ProtocolError("too_large", f"frame of {len(frame)} bytes > limit {max_bytes}")
    try:
        msg = msgpack.unpackb(bytes(frame), raw=False, strict_map_key=True,
                              max_bin_len=max_bytes, max_str_len=2**20,
                              max_array_len=2**20, max_map_len=2**10)
    except Exception as e:  # msgpack raises several types for truncated or invalid bytes
        raise ProtocolError("malformed", f"not a msgpack message ({type(e).__name__})") from None
    if not isinstance(msg, dict):
        raise ProtocolError("malformed", f"message must be a map, got {type(msg).__name__}")
    if msg.get("v") != SCHEMA_VERSION:
        raise ProtocolError("schema_version",
                            f"schema version {msg.get('v')!r}, this rivc speaks {SCHEMA_VERSION}")
    if msg.get("type") not in MESSAGE_TYPES:
        raise ProtocolError("unknown_type", f"unknown message type {msg.get('type')!r}")
    return msg


def pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(d: object, name: str) -> np.ndarray:
    """The array of field ``name``, checked for dtype, shape and size; read-only copy-free."""
    if not isinstance(d, dict) or set(d) != {"dtype", "shape", "data"}:
        raise ProtocolError("bad_array", f"{name} must be a map with dtype, shape and data")
    dtype, shape, data = d["dtype"], d["shape"], d["data"]
    if dtype not in ARRAY_DTYPES:
        raise ProtocolError("bad_dtype",
                            f"{name} has dtype {dtype!r}; allowed {sorted(ARRAY_DTYPES)}")
    if not (isinstance(shape, list) and all(isinstance(s, int) and s >= 0 for s in shape)
            and len(shape) <= 8):
        raise ProtocolError("bad_shape", f"{name} has shape {shape!r}")
    if not isinstance(data, bytes):
        raise ProtocolError("bad_array", f"{name} data must be bytes")
    dt = np.dtype(dtype)
    if math.prod(shape) * dt.itemsize != len(data):
        raise ProtocolError("bad_shape", f"{name}: {len(data)} bytes do not hold {dtype}{shape}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


@dataclass(frozen=True)
class EnvSpec:
    """What the learner knows of the task: the spaces a sample batch must fit."""

    obs_shape: tuple[int, ...]
    obs_dtype: str
    n_actions: int


def _field(msg: dict, name: str, kind: type | tuple[type, ...]) -> object:
    v = msg.get(name)
    if not isinstance(v, kind) or isinstance(v, bool) and kind is int:
        raise ProtocolError("bad_field", f"field {name!r} must be {kind}, got {type(v).__name__}")
    return v


def validate_samples(msg: dict, spec: EnvSpec, *, max_transitions: int) -> Transitions:
    """The transitions of a ``samples`` message, or :class:`ProtocolError`.

    Checks: every array present with the task's dtype and shape, the same number of rows,
    at most ``max_transitions`` rows, finite observations and rewards, actions in
    ``0..n_actions−1``, boolean flags. Nothing is stored by this function.
    """
    arrays = {}
    for name in ("obs", "actions", "rewards", "next_obs", "terminated", "truncated"):
        arrays[name] = unpack_array(msg.get(name), name)
    n = len(arrays["actions"])
    if n > max_transitions:
        raise ProtocolError("too_many", f"{n} transitions > limit {max_transitions}")
    want = {"obs": (spec.obs_dtype, (n, *spec.obs_shape)),
            "next_obs": (spec.obs_dtype, (n, *spec.obs_shape)),
            "actions": ("int64", (n,)), "rewards": ("float32", (n,)),
            "terminated": ("bool", (n,)), "truncated": ("bool", (n,))}
    for name, (dtype, shape) in want.items():
        a = arrays[name]
        if a.dtype.name != dtype or a.shape != shape:
            raise ProtocolError("bad_shape", f"{name} is {a.dtype.name}{list(a.shape)}, "
                                             f"expected {dtype}{list(shape)}")
    for name in ("obs", "next_obs", "rewards"):
        if arrays[name].dtype.kind == "f" and not np.isfinite(arrays[name]).all():
            raise ProtocolError("non_finite", f"{name} holds NaN or infinite values")
    a = arrays["actions"]
    if n and (a.min() < 0 or a.max() >= spec.n_actions):
        raise ProtocolError("bad_action",
                            f"actions must be in 0..{spec.n_actions - 1}, got {a.min()}..{a.max()}")
    version = _field(msg, "version", int)
    return Transitions(**arrays, policy_version=np.full(n, version, dtype=np.int64))
