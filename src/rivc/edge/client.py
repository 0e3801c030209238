"""An edge: an environment (a robot or a simulator) and a policy runtime, over ZeroMQ.

The edge drives the conversation with a DEALER socket: ``hello``, then ``ready`` → ``assign``
(or ``wait``), ``get_policy`` when the assigned version is new (the artifact's SHA-256 must
match the hash in the assignment), the episodes, ``samples`` → ``ack``. Every request waits at
most ``timeout_s``; on a time-out the socket is closed, a new one connects, the edge says
hello again and resends the batch it had not seen acknowledged (same sequence number, so the
learner stores it once). It never imports training code: the policy is data (rivc-snn,
rivc-rstdp or rivc-fpnn bytes) run by its runtime.
"""

from __future__ import annotations

import hashlib
import itertools
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import zmq
import zmq.auth

from rivc.data.rollout import run_episodes
from rivc.edge.protocol import ProtocolError, decode, encode, pack_array
from rivc.envs import make_env


def load_runtime(kind: str, artifact: bytes):
    if kind == "snn":
        from rivc.snn import SNN

        return SNN.from_bytes(artifact)
    if kind == "rstdp":
        from rivc.algos.rstdp import RSTDPNet

        return RSTDPNet.from_bytes(artifact)
    if kind == "fpnn":
        from rivc.snn.fpnn import FPNN

        return FPNN.from_bytes(artifact)
    raise ProtocolError("unknown_runtime", f"this edge cannot run {kind!r} policies")


class Edge:
    def __init__(self, *, connect: str, env_id: str, horizon: int, edge_id: str | None = None,
                 secret_key: Path | None = None, server_key: Path | None = None,
                 timeout_s: float = 10.0, log: Callable[[str], None] = print,
                 env_options=()) -> None:
        self.connect, self.timeout_ms = connect, int(timeout_s * 1000)
        self.edge_id = edge_id or f"edge-{uuid.uuid4().hex[:8]}"
        self.env_id, self.horizon = env_id, horizon
        self.env = make_env(env_id, horizon=horizon, options=env_options)
        self.log = log
        self.keys = None
        if secret_key is not None:
            if server_key is None:
                raise ValueError("--key needs --server-key (the learner's public key)")
            public, secret = zmq.auth.load_certificate(str(secret_key))
            server_public, _ = zmq.auth.load_certificate(str(server_key))
            self.keys = (public, secret, server_public)
        self.ctx = zmq.Context()
        self.sock = None
        self.runtimes: dict[int, object] = {}
        self.seq = itertools.count()
        self.policy_s = 0.0
        self.episodes_done = 0

    # --------------------------------------------------------------------- connection
    def _open(self) -> None:
        if self.sock is not None:
            self.sock.close(0)
        self.sock = self.ctx.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        if self.keys is not None:
            self.sock.curve_publickey, self.sock.curve_secretkey, self.sock.curve_serverkey = \
                self.keys
        self.sock.connect(self.connect)

    def _request(self, msg: dict) -> dict | None:
        """Send ``msg`` and wait for the reply; ``None`` on a time-out."""
        self.sock.send(encode(msg))
        if not self.sock.poll(self.timeout_ms):
            return None
        reply = decode(self.sock.recv())
        if reply["type"] == "error":
            self.log(f"learner refused {msg['type']}: {reply.get('message')}")
        return reply

    def _hello(self) -> bool:
        space = self.env.observation_space
        caps = {"env": self.env_id, "horizon": self.horizon, "obs_shape": list(space.shape),
                "obs_dtype": space.dtype.name, "n_actions": int(self.env.action_space.n),
                "runtimes": ["snn", "rstdp", "fpnn"]}
        reply = self._request({"type": "hello", "edge_id": self.edge_id, "capabilities": caps})
        if reply is not None and reply["type"] == "error":
            raise RuntimeError(f"learner refused this edge: {reply.get('message')}")
        return reply is not None and reply["type"] == "welcome"

    def _connect(self, give_up_at: float) -> None:
        while time.monotonic() < give_up_at:
            self._open()
            if self._hello():
                self.log(f"{self.edge_id}: connected to {self.connect}")
                return
            self.log(f"{self.edge_id}: no answer from {self.connect}; retrying")
        raise TimeoutError(f"no learner at {self.connect}")

    # --------------------------------------------------------------------- work
    def _policy(self, assign: dict):
        version = assign["version"]
        self.policy_s = 0.0
        if version not in self.runtimes:
            t0 = time.monotonic()
            reply = self._request({"type": "get_policy", "version": version})
            self.policy_s = time.monotonic() - t0
            if reply is None or reply["type"] != "policy":
                return None
            digest = hashlib.sha256(reply["artifact"]).hexdigest()
            if digest != assign["policy_hash"] or digest != reply["hash"]:
                raise ProtocolError("bad_hash", f"policy v{version} hash mismatch")
            self.runtimes = {version: load_runtime(reply["runtime"], reply["artifact"])}
        return self.runtimes[version]

    def _episode(self, assign: dict, runtime) -> dict:
        from rivc.loop import SoftmaxPolicy

        act = SoftmaxPolicy(runtime, beta=assign["beta"], episode_seeds=assign["action_seeds"])
        ro = run_episodes([self.env], act, seeds=assign["episode_seeds"],
                          policy_version=assign["version"])
        t = ro.transitions
        return {"type": "samples", "edge_id": self.edge_id, "version": assign["version"],
                "seq": next(self.seq), "episode_ids": assign["episode_ids"],
                "policy_s": self.policy_s,
                "returns": ro.episode_returns, "lengths": ro.episode_lengths,
                **{k: pack_array(getattr(t, k)) for k in
                   ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")}}

    def run(self, *, max_episodes: int | None = None, reconnect_s: float = 600.0) -> int:
        """Work until the learner has been silent for ``reconnect_s`` (or ``max_episodes``)."""
        self._connect(time.monotonic() + reconnect_s)
        unacked = None
        while max_episodes is None or self.episodes_done < max_episodes:
            if unacked is not None:
                reply = self._request(unacked)
                if reply is None:
                    self._connect(time.monotonic() + reconnect_s)
                    continue
                if reply["type"] == "ack":
                    self.episodes_done += 1
                unacked = None
                continue
            reply = self._request({"type": "ready", "edge_id": self.edge_id})
            if reply is None:
                self._connect(time.monotonic() + reconnect_s)
                continue
            if reply["type"] == "error" and reply.get("code") == "not_registered":
                self._connect(time.monotonic() + reconnect_s)  # the learner restarted
                continue
            if reply["type"] == "wait":
                time.sleep(float(reply.get("seconds", 0.05)))
                continue
            if reply["type"] != "assign":
                continue
            runtime = self._policy(reply)
            if runtime is not None:
                unacked = self._episode(reply, runtime)
        return self.episodes_done

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close(0)
        self.ctx.term()
