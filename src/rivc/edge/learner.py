"""The learner's side of the network: a ZeroMQ ROUTER serving any number of edges.

:class:`NetworkCollector` is a :class:`rivc.loop.Collector`: ``collect(policy, n_episodes)``
hands the iteration's episodes out one at a time to the edges that ask for work, and returns
once every episode's transitions are in, in episode order — the same ``Rollout`` as the
in-process :class:`rivc.loop.LocalCollector` (episodes are seeded one by one, so which edge
ran which episode changes nothing).

Faults: an assigned episode whose samples are not back within ``episode_timeout_s`` goes back
to the queue for any edge (its first edge may have died); whichever copy arrives first is
kept, later ones are counted as duplicates. A batch resent after a lost ``ack`` (same edge id
and sequence number) is acknowledged again and stored once. Samples of an older policy
version are counted as stale and dropped (or kept, ``keep_stale``). Every message is
validated (:mod:`rivc.edge.protocol`); a bad one gets an ``error`` reply and a log line and
changes nothing.
"""

from __future__ import annotations

import hashlib
import ipaddress
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import zmq
import zmq.auth

from rivc.data.buffer import Transitions
from rivc.data.rollout import Rollout
from rivc.edge.protocol import EnvSpec, ProtocolError, decode, encode, validate_samples

RUNTIME_KINDS = {"SNN": "snn", "RSTDPNet": "rstdp", "FPNN": "fpnn"}


def is_loopback(endpoint: str) -> bool:
    """Whether a ZeroMQ endpoint only listens on this machine (tcp to 127.0.0.0/8 or ::1,
    or ipc/inproc)."""
    u = urlparse(endpoint)
    if u.scheme in ("ipc", "inproc"):
        return True
    host = (u.hostname or "").strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class _Edge:
    identity: bytes
    edge_id: str
    last_seen: float
    samples: int = 0


@dataclass
class _Iteration:
    version: int
    artifact: bytes
    digest: str
    runtime: str
    beta: float
    resets: list[int]
    action_seeds: list[int]
    pending: deque = field(default_factory=deque)
    assigned: dict = field(default_factory=dict)
    given: dict = field(default_factory=dict)
    """episode → every edge it was handed to (a late first copy is still welcome)."""
    results: dict = field(default_factory=dict)
    stale: list = field(default_factory=list)


class NetworkCollector:
    """Serve policies to edges and gather their samples (see the module docstring)."""

    def __init__(self, *, bind: str, env_id: str, horizon: int,
                 keys_dir: Path | None = None, max_transitions: int = 100_000,
                 episode_timeout_s: float = 30.0, keep_stale: bool = False,
                 log: Callable[[str], None] = print) -> None:
        if keys_dir is None and not is_loopback(bind):
            raise ValueError(
                f"refusing to bind {bind!r} without keys: anything on the network could "
                "connect and send samples. Generate keys with `rivc keys DIR` and pass "
                "--keys DIR, or bind to 127.0.0.1")
        self.env_id, self.horizon = env_id, horizon
        self.max_transitions = max_transitions
        self.episode_timeout_s = episode_timeout_s
        self.keep_stale = keep_stale
        self.log = log
        self.spec: EnvSpec | None = None
        self.edges: dict[str, _Edge] = {}
        self.seen: set[tuple[str, int]] = set()
        self.stats: Counter = Counter()
        self.rejected: Counter = Counter()
        self.ctx = zmq.Context()
        self.auth = None
        self.sock = self.ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if keys_dir is not None:
            self._secure(Path(keys_dir))
        self.sock.bind(bind)
        self.endpoint = self.sock.getsockopt_string(zmq.LAST_ENDPOINT)
        self.current: _Iteration | None = None

    def _secure(self, keys_dir: Path) -> None:
        from zmq.auth.thread import ThreadAuthenticator

        secret = keys_dir / "server.key_secret"
        allowed = keys_dir / "edges"
        if not secret.exists() or not allowed.is_dir():
            raise ValueError(f"{keys_dir} must hold server.key_secret and an edges/ folder of "
                             "allowed edge public keys (`rivc keys` makes both)")
        self.auth = ThreadAuthenticator(self.ctx)
        self.auth.start()
        self.auth.configure_curve(domain="*", location=str(allowed))
        public, private = zmq.auth.load_certificate(str(secret))
        self.sock.curve_secretkey = private
        self.sock.curve_publickey = public
        self.sock.curve_server = True

    # ------------------------------------------------------------------------- serving
    def wait_for_edges(self, n: int, timeout_s: float = 300.0) -> EnvSpec:
        """Serve until ``n`` edges said hello; returns the task's spaces (from the edges)."""
        deadline = time.monotonic() + timeout_s
        while len(self.edges) < n or self.spec is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"only {len(self.edges)} of {n} edges connected in "
                                   f"{timeout_s:.0f} s")
            self._serve_once(200)
        return self.spec

    def spaces(self) -> tuple[tuple[int, ...], int, str]:
        """The task's spaces, as the first edge reported them (waits for one edge)."""
        spec = self.spec or self.wait_for_edges(1)
        return spec.obs_shape, spec.n_actions, spec.obs_dtype

    def collect(self, policy, *, n_episodes: int) -> Rollout:
        from rivc.loop import episode_seeds

        resets, action_seeds = episode_seeds(policy.seed, n_episodes)
        artifact = policy.runtime.to_bytes()
        it = _Iteration(version=policy.version, artifact=artifact,
                        digest=hashlib.sha256(artifact).hexdigest(),
                        runtime=RUNTIME_KINDS[type(policy.runtime).__name__],
                        beta=policy.beta, resets=resets, action_seeds=action_seeds,
                        pending=deque(range(n_episodes)))
        self.current = it
        while len(it.results) < n_episodes:
            self._serve_once(100)
            self._requeue_overdue(it)
        return self._rollout(it)

    def _requeue_overdue(self, it: _Iteration) -> None:
        now = time.monotonic()
        for ep, (edge_id, t0) in list(it.assigned.items()):
            if ep not in it.results and now - t0 > self.episode_timeout_s:
                del it.assigned[ep]
                it.pending.appendleft(ep)
                self.stats["reassigned"] += 1
                self.log(f"episode {ep} of v{it.version} overdue from {edge_id}; reassigning")

    def _rollout(self, it: _Iteration) -> Rollout:
        parts = [it.results[ep] for ep in range(len(it.results))]
        return Rollout(transitions=Transitions.concat([p[0] for p in parts] + it.stale),
                       episode_returns=[p[1] for p in parts],
                       episode_lengths=[p[2] for p in parts], policy_version=it.version)

    def _serve_once(self, timeout_ms: int) -> None:
        if not self.sock.poll(timeout_ms):
            return
        frames = self.sock.recv_multipart()
        self.stats["bytes_in"] += sum(len(f) for f in frames)
        identity, body = frames[0], frames[-1]
        try:
            if len(frames) != 2:
                raise ProtocolError("malformed", f"expected one frame, got {len(frames) - 1}")
            reply = self._handle(identity, decode(body, max_bytes=64 * 2**20))
        except ProtocolError as e:
            self.rejected[e.code] += 1
            self.log(f"rejected a message from {identity.hex()[:8]}: {e}")
            reply = {"type": "error", "code": e.code, "message": str(e)}
        self._send(identity, reply)

    def _send(self, identity: bytes, msg: dict) -> None:
        frame = encode(msg)
        self.stats["bytes_out"] += len(frame)
        self.sock.send_multipart([identity, frame])

    def _edge(self, identity: bytes, msg: dict) -> _Edge:
        edge_id = msg.get("edge_id")
        e = self.edges.get(edge_id) if isinstance(edge_id, str) else None
        if e is None:
            raise ProtocolError("not_registered", f"edge {edge_id!r} has not said hello")
        e.identity, e.last_seen = identity, time.monotonic()
        return e

    def _handle(self, identity: bytes, msg: dict) -> dict:
        kind = msg["type"]
        if kind == "hello":
            return self._hello(identity, msg)
        if kind == "ready":
            return self._ready(self._edge(identity, msg))
        if kind == "get_policy":
            return self._policy(msg)
        if kind == "samples":
            return self._samples(self._edge(identity, msg), msg)
        raise ProtocolError("unexpected", f"a learner does not accept {kind!r} messages")

    def _hello(self, identity: bytes, msg: dict) -> dict:
        edge_id, caps = msg.get("edge_id"), msg.get("capabilities")
        if not (isinstance(edge_id, str) and 0 < len(edge_id) <= 64 and isinstance(caps, dict)):
            raise ProtocolError("bad_field", "hello needs an edge_id (1–64 chars) and "
                                             "capabilities")
        if caps.get("env") != self.env_id or caps.get("horizon") != self.horizon:
            raise ProtocolError("wrong_task",
                                f"edge runs {caps.get('env')!r} T={caps.get('horizon')}, "
                                f"this learner {self.env_id!r} T={self.horizon}")
        try:
            spec = EnvSpec(obs_shape=tuple(int(s) for s in caps["obs_shape"]),
                           obs_dtype=str(caps["obs_dtype"]), n_actions=int(caps["n_actions"]))
        except (KeyError, TypeError, ValueError):
            raise ProtocolError("bad_field", "capabilities need obs_shape, obs_dtype, "
                                             "n_actions") from None
        if self.spec is None:
            self.spec = spec
        elif spec != self.spec:
            raise ProtocolError("wrong_task", f"edge spaces {spec} differ from {self.spec}")
        known = edge_id in self.edges
        self.edges[edge_id] = _Edge(identity, edge_id, time.monotonic())
        self.log(f"edge {edge_id} {'re-registered' if known else 'connected'}")
        return {"type": "welcome", "max_transitions": self.max_transitions}

    def _ready(self, edge: _Edge) -> dict:
        it = self.current
        if it is None or not it.pending:
            return {"type": "wait", "seconds": 0.05}
        ep = it.pending.popleft()
        it.assigned[ep] = (edge.edge_id, time.monotonic())
        it.given.setdefault(ep, set()).add(edge.edge_id)
        return {"type": "assign", "version": it.version, "policy_hash": it.digest,
                "beta": it.beta, "runtime": it.runtime, "episode_ids": [ep],
                "episode_seeds": [it.resets[ep]], "action_seeds": [it.action_seeds[ep]]}

    def _policy(self, msg: dict) -> dict:
        it = self.current
        if it is None or msg.get("version") != it.version:
            raise ProtocolError("unknown_version", f"no policy version {msg.get('version')!r}")
        self.stats["policy_downloads"] += 1
        return {"type": "policy", "version": it.version, "hash": it.digest,
                "runtime": it.runtime, "artifact": it.artifact, "beta": it.beta}

    def _samples(self, edge: _Edge, msg: dict) -> dict:
        seq = msg.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise ProtocolError("bad_field", "samples need an integer seq")
        if (edge.edge_id, seq) in self.seen:
            self.stats["duplicates"] += 1
            return {"type": "ack", "seq": seq, "duplicate": True}
        if self.spec is None:
            raise ProtocolError("not_registered", "no task spaces known yet")
        batch = validate_samples(msg, self.spec, max_transitions=self.max_transitions)
        it = self.current
        eps, rets, lens = msg.get("episode_ids"), msg.get("returns"), msg.get("lengths")
        if not (isinstance(eps, list) and isinstance(rets, list) and isinstance(lens, list)
                and len(eps) == len(rets) == len(lens) == 1 and isinstance(eps[0], int)
                and isinstance(lens[0], int) and lens[0] == len(batch)
                and isinstance(rets[0], (int, float)) and np.isfinite(rets[0])):
            raise ProtocolError("bad_field", "samples carry one episode: episode_ids, returns "
                                             "and lengths of one element matching the rows")
        current = it is not None and msg["version"] == it.version
        if current and edge.edge_id not in it.given.get(eps[0], ()):
            raise ProtocolError("not_assigned", f"episode {eps[0]} of v{it.version} was not "
                                                f"given to {edge.edge_id}")
        policy_s = msg.get("policy_s", 0.0)
        if isinstance(policy_s, (int, float)) and math.isfinite(policy_s) and policy_s >= 0:
            self.stats["policy_transfer_s"] += float(policy_s)
        self.seen.add((edge.edge_id, seq))
        if it is None or msg["version"] != it.version:
            self.stats["stale"] += 1
            if self.keep_stale and it is not None:
                it.stale.append(batch)  # into D, tagged with its own policy version
        elif eps[0] in it.results:
            self.stats["duplicate_episodes"] += 1
        else:
            it.results[eps[0]] = (batch, float(rets[0]), int(lens[0]))
            edge.samples += len(batch)
        return {"type": "ack", "seq": seq, "duplicate": False}

    def iteration_stats(self) -> dict:
        """Observability since the last call (one iteration), merged into the metrics row."""
        out = {
            "edges_connected": len(self.edges),
            "samples_per_edge": {e.edge_id: e.samples for e in self.edges.values()},
            "rejected": dict(self.rejected),
            "duplicates": self.stats["duplicates"] + self.stats["duplicate_episodes"],
            "stale": self.stats["stale"],
            "reassigned": self.stats["reassigned"],
            "bytes_in": self.stats["bytes_in"],
            "bytes_out": self.stats["bytes_out"],
            "policy_downloads": self.stats["policy_downloads"],
            "policy_transfer_s": self.stats["policy_transfer_s"],
        }
        self.stats, self.rejected = Counter(), Counter()
        for e in self.edges.values():
            e.samples = 0
        return out

    def close(self) -> None:
        self.sock.close(0)
        if self.auth is not None:
            self.auth.stop()
        self.ctx.term()
