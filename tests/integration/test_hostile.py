"""Hostile peers against real ``rivc serve`` / ``rivc edge`` processes on loopback sockets
(docs/network.md, "Threat model"). No mocks: every learner and edge is its own process.

Already covered elsewhere, and not repeated here: hostile frames and fields decoded in-process
(tests/unit/test_protocol.py); random bytes, named hostile messages, forged sessions, stale
and resent batches on a live learner, an edge whose key is not listed, and a networked run
equal to the in-process one (tests/integration/test_network.py).
"""

import hashlib
import math
import socket
import struct
import subprocess
import sys
import threading
import time

import msgpack
import pytest
import torch
import zmq
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from rivc import protocol as P
from rivc.learn.run import read_metrics
from rivc.protocol import decode, encode
from rivc.runtime.snn import SNN, SNNLayer
from tests.integration.test_network import (
    CAPS,
    TINY,
    bad_samples,
    edge,
    free_port,
    raw_client,
    start,
    wait,
)

MiB = 2**20


# ----------------------------------------------------------------------------- helpers
def vm_mib(pid: int, key: str = "VmHWM") -> float | None:
    """``key`` of /proc/PID/status in MiB (VmHWM: the peak resident set so far)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


class Peaks(threading.Thread):
    """Reads the VmHWM of some processes every 20 ms until stopped. VmHWM only grows, so the
    last reading of a process is its peak up to at most 20 ms before it ended."""

    def __init__(self, procs) -> None:
        super().__init__(daemon=True)
        self.procs, self.peak, self.done = list(procs), {}, threading.Event()

    def run(self) -> None:
        while not self.done.wait(0.02):
            for p in self.procs:
                v = vm_mib(p.pid)
                if v is not None:
                    self.peak[p.pid] = v

    def stop(self) -> dict:
        self.done.set()
        self.join()
        return self.peak


def wait_listening(port: int, proc, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the learner ended before listening"
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.05)
    raise AssertionError(f"nothing listens on port {port}")


@pytest.fixture
def reap():
    """``reap(proc)`` returns ``proc``, killed at the end of the test if still running."""
    procs = []

    def add(proc):
        procs.append(proc)
        return proc

    yield add
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def no_traceback(*texts: str) -> None:
    for text in texts:
        assert "Traceback" not in text, text[-3000:]


# ------------------------------------------------- 1. oversized and slow frames (ZMTP 3.0)
LIMIT_MB = 4
"""The learner's --max-frame-mb in test 1."""
BIG_MB = 20
"""Each oversized frame: 5 × the limit."""
GREETING = (b"\xff" + b"\x00" * 8 + b"\x7f"  # signature
            + b"\x03\x00"  # ZMTP 3.0
            + b"NULL".ljust(20, b"\x00")  # mechanism
            + b"\x00" + b"\x00" * 31)  # as-server, filler
_READY_BODY = b"\x05READY" + b"\x0bSocket-Type" + struct.pack(">I", 6) + b"DEALER"
READY = b"\x04" + bytes([len(_READY_BODY)]) + _READY_BODY  # a short command frame


def zmtp_peer(port: int, announce: int) -> socket.socket:
    """A raw TCP peer that does the ZMTP handshake as a DEALER, then starts one long frame of
    ``announce`` bytes and sends none of its body."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.sendall(GREETING + READY + b"\x02" + struct.pack(">Q", announce))
    return s


def closed_by_peer(s: socket.socket, timeout: float) -> bool:
    """Whether the other end closes ``s`` within ``timeout`` s (reading what it sends)."""
    s.settimeout(0.5)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if not s.recv(65536):
                return True
        except TimeoutError:
            continue
        except ConnectionError:
            return True
    return False


class Flood(threading.Thread):
    """Every 0.5 s: one BIG_MB frame on each of three raw DEALERs, and 1 KiB more of a frame
    that announced 3 MiB (under the limit) on a raw TCP peer; until stopped."""

    def __init__(self, ctx, port: int) -> None:
        super().__init__(daemon=True)
        self.dealers = []
        for _ in range(3):
            d = ctx.socket(zmq.DEALER)
            d.setsockopt(zmq.LINGER, 0)
            d.connect(f"tcp://127.0.0.1:{port}")
            self.dealers.append(d)
        self.trickler = zmtp_peer(port, 3 * MiB)
        self.frame = b"\x00" * (BIG_MB * MiB)
        self.sent = self.trickled = 0
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.wait(0.5):
            for d in self.dealers:
                try:
                    d.send(self.frame, copy=False, flags=zmq.NOBLOCK)
                    self.sent += 1
                except zmq.Again:  # reconnecting after the learner dropped it
                    pass
            try:
                self.trickled += self.trickler.send(b"\x00" * 1024)
            except OSError:  # the learner has ended
                pass

    def stop(self) -> None:
        self.done.set()
        self.join()
        for d in self.dealers:
            d.close(0)
        self.trickler.close()


def test_oversized_and_slow_frames_while_a_good_edge_finishes(tmp_path, reap):
    """Two identical learners (--max-frame-mb 4) with one good edge each; one of them is
    attacked during the whole run: a peer announcing a 1 TiB frame, a handshake that never
    finishes, a 3 MiB frame trickled 1 KiB at a time, and 20 MiB frames on three DEALERs."""
    runs = {}
    for name in ("baseline", "attacked"):
        port = free_port()
        runs[name] = port, reap(start("serve", *TINY, "--iterations", 2, "--edges", 1,
                                      "--max-frame-mb", LIMIT_MB, "--bind",
                                      f"tcp://127.0.0.1:{port}", "--out", tmp_path / name))
    peaks = Peaks(proc for _, proc in runs.values())
    peaks.start()
    for port, proc in runs.values():
        wait_listening(port, proc)
    port, attacked = runs["attacked"]
    ctx = zmq.Context()
    huge = zmtp_peer(port, 2**40)
    assert closed_by_peer(huge, 10), "a frame announced above --max-frame-mb was not dropped"
    stalled = socket.create_connection(("127.0.0.1", port))
    stalled.sendall(GREETING[:5])  # and never the rest
    flood = Flood(ctx, port)
    flood.start()
    edges = [reap(edge(p, "good", "--max-episodes", 4)) for p, _ in runs.values()]
    try:
        codes = [wait(proc) for _, proc in runs.values()]
    finally:
        flood.stop()
        stalled.close()
        huge.close()
        peak = peaks.stop()
        ctx.term()
    assert codes == [0, 0]
    assert [wait(e, 60) for e in edges] == [0, 0]
    base, hit = (read_metrics(tmp_path / name) for name in runs)
    assert len(base) == len(hit) == 2
    assert [r["samples"] for r in hit] == [r["samples"] for r in base]  # the attack changed
    assert [r["reward_mean"] for r in hit] == [r["reward_mean"] for r in base]  # nothing
    assert flood.sent >= 3 and flood.trickled > 0  # the attack really ran ...
    assert sum(r["bytes_in"] for r in hit) < LIMIT_MB * MiB  # ... and no big frame was read
    base_mib, hit_mib = peak[runs["baseline"][1].pid], peak[attacked.pid]
    # The bound, from the configuration: a frame announced above --max-frame-mb is dropped
    # at its header, before any of it is buffered, so the only hostile bytes the learner may
    # hold are those of the trickled frame, at most LIMIT_MB; plus 16 MiB for allocator and
    # ZeroMQ buffers of the extra connections. With no effective limit (--max-frame-mb 1000
    # for the attacked learner) it reads every 20 MiB frame: 592.6 MiB against a 355.2 MiB
    # baseline measured, and the assertion fails.
    bound = base_mib + LIMIT_MB + 16
    print(f"\nlearner VmHWM: baseline {base_mib:.1f} MiB, under attack {hit_mib:.1f} MiB "
          f"(bound {bound:.1f} MiB); {flood.sent} frames of {BIG_MB} MiB sent, "
          f"{flood.trickled} bytes trickled")
    assert hit_mib <= bound


# --------------------------------------------------- 2. a hostile learner against an edge
def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def snn_artifact(*, hidden=8, inputs=4, timesteps=15, sigma=1.0, weight=0.5) -> bytes:
    """A well-formed rivc-snn artifact (float weights) for CartPole, or a hostile one. Half
    of the first layer's rows are negated, so that some neurons fire whatever the sign of the
    observation."""
    signs = torch.tensor([(-1.0) ** i for i in range(hidden)]).unsqueeze(1)
    layers = (SNNLayer("linear", signs * torch.full((hidden, inputs), weight), grid=1),
              SNNLayer("linear", torch.full((2, hidden), weight), grid=1))
    return SNN(layers=layers, sigma=sigma, neuron="rate-exact", timesteps=timesteps).to_bytes()


GOOD = snn_artifact()
GARBAGE = b"\xc1\x00 not MessagePack"
WELCOME = encode(P.Welcome(session="5e55" * 4, max_transitions=1000))
ESC = "\x1b[2J\x1b[31m"
"""Terminal control sequences a hostile learner slips into the text an edge logs."""


def assign(artifact: bytes = GOOD, **changes) -> bytes:
    """An assignment; ``encode`` checks no bounds, so it sends whatever a hostile learner
    wants."""
    fields = dict(version=0, policy_hash=sha(artifact), runtime="rivc-snn", beta=1.0,
                  episode_ids=[0], episode_seeds=[1], action_seeds=[2])
    return encode(P.Assign(**{**fields, **changes}))


def policy(artifact: bytes = GOOD, digest: str | None = None) -> bytes:
    return encode(P.Policy(version=0, hash=digest or sha(artifact), runtime="rivc-snn",
                           artifact=artifact, beta=1.0))


def serving(artifact: bytes) -> dict:
    return {P.Hello: WELCOME, P.Ready: assign(artifact), P.GetPolicy: policy(artifact)}


def unknown_field() -> bytes:
    wire = msgpack.unpackb(encode(P.Wait(seconds=0.1)))
    wire[ESC] = 1
    return msgpack.packb(wire)


UNDECODABLE = {
    # replies the edge cannot decode, taken in turn: it reconnects until --give-up
    P.Hello: (GARBAGE, WELCOME),
    P.Ready: (encode(P.Wait(seconds=1e9)), unknown_field(),
              assign(episode_ids=list(range(5000)), episode_seeds=[1] * 5000,
                     action_seeds=[2] * 5000)),
}
HOSTILE_LEARNERS = {
    # edge id: (reply to each request type, exit code, what the edge says on its way out)
    "undecodable": (UNDECODABLE, 0, "rivc edge: "),  # no learner at ... / nothing useful ...
    "seed-mismatch": ({P.Hello: WELCOME, P.Ready: assign(episode_seeds=[1, 2, 3])}, 1,
                      "assignment of 1 episodes with 3 reset"),
    "refused": ({P.Hello: encode(P.Error(code="no", message=f"go away{ESC}"))}, 1,
                "learner refused this edge"),
    # a learner whose run is over says so, before or after the hello: exit 0 at once
    "over-at-hello": ({P.Hello: encode(P.Error(code="finished", message="over"))}, 0,
                      "the learner's run is over"),
    "over-at-ready": ({P.Hello: WELCOME, P.Ready: encode(P.Error(code="finished",
                                                                  message="over"))}, 0,
                      "edge over-at-ready: 0 episodes, the learner's run is over"),
    "header-bomb": (serving(struct.pack("<Q", 2**63) + b"{}"), 1, "truncated safetensors"),
    "bad-hash": ({**serving(GOOD), P.GetPolicy: policy(GOOD, "0" * 64)}, 1, "SHA-256"),
    "timesteps": (serving(snn_artifact(timesteps=10**6)), 1, "1000000 timesteps"),
    "wrong-shape": (serving(snn_artifact(inputs=5)), 1, "does not fit observations"),
    "inf-policy": (serving(snn_artifact(sigma=1e300, weight=3e38)), 1, "non-finite"),
    # 120 kB of weights, far inside --max-weights, but 20 000 neurons × 4095 timesteps:
    # ~2 GB of membrane values for one action if it were run
    "neuron-bomb": (serving(snn_artifact(hidden=20_000, timesteps=4095)), 1, "neuron-steps"),
}


class HostileLearner(threading.Thread):
    """A ROUTER that answers each edge (known by the id in its hello) from its script."""

    def __init__(self, ctx) -> None:
        super().__init__(daemon=True)
        self.sock = ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.port = self.sock.bind_to_random_port("tcp://127.0.0.1")
        self.who: dict[bytes, str] = {}
        self.requests: dict[str, int] = {}
        self.turns: dict[tuple, int] = {}
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            if self.sock.poll(50):
                identity, frame = self.sock.recv_multipart()
                try:
                    reply = self.reply(identity, decode(frame))
                except P.ProtocolError:  # a real edge only sends well-formed requests
                    reply = GARBAGE
                self.sock.send_multipart([identity, reply])

    def reply(self, identity: bytes, msg) -> bytes:
        if isinstance(msg, P.Hello):
            self.who[identity] = msg.edge_id
        name = self.who.get(identity, "")
        self.requests[name] = self.requests.get(name, 0) + 1
        reply = HOSTILE_LEARNERS.get(name, ({},))[0].get(type(msg), GARBAGE)
        if isinstance(reply, tuple):  # in turn
            turn = self.turns[name, type(msg)] = self.turns.get((name, type(msg)), -1) + 1
            reply = reply[turn % len(reply)]
        return reply

    def stop(self) -> None:
        self.done.set()
        self.join()
        self.sock.close(0)


def hostile_edge(port: int, name: str, log_dir, reap):
    """A real edge (its stdout and stderr in files: a reconnecting edge logs a lot)."""
    out, err = (open(log_dir / f"{name}.{s}", "w+") for s in ("out", "err"))
    proc = subprocess.Popen([sys.executable, "-m", "rivc.cli", "edge", "--connect",
                             f"tcp://127.0.0.1:{port}", "--horizon", "20", "--edge-id", name,
                             "--timeout", "1", "--give-up", "3"], stdout=out, stderr=err)
    return reap(proc), out, err


def read_back(f, close=True) -> str:
    f.seek(0)
    text = f.read()
    if close:
        f.close()
    return text


def test_a_hostile_learner_cannot_hang_crash_or_bloat_an_edge(tmp_path, reap):
    """Each edge meets its own hostile learner; every one ends within a bounded time: one
    line on stderr and exit 1 for a reply it refuses to act on, or reconnecting until
    --give-up (3 s) for replies it cannot decode. No traceback, no raw control characters,
    and no edge grows past the memory of the edge that never got a policy, plus 64 MiB. (An
    edge against a real learner collects exactly the in-process samples:
    test_network.py::test_two_edges_equal_the_in_process_run.)"""
    ctx = zmq.Context()
    learner = HostileLearner(ctx)
    learner.start()
    edges = {name: hostile_edge(learner.port, name, tmp_path, reap)
             for name in HOSTILE_LEARNERS}
    peaks = Peaks(proc for proc, _, _ in edges.values())
    peaks.start()
    t0 = time.monotonic()
    try:
        codes = {name: wait(proc, 90) for name, (proc, _, _) in edges.items()}
    finally:
        took = time.monotonic() - t0
        peak = peaks.stop()
        learner.stop()
        ctx.term()
    logs = {name: (read_back(out), read_back(err)) for name, (_, out, err) in edges.items()}
    for name, (stdout, stderr) in logs.items():
        _, code, says = HOSTILE_LEARNERS[name]
        assert learner.requests.get(name), f"{name} never reached its learner"
        no_traceback(stdout, stderr)
        assert "\x1b" not in stdout + stderr, f"{name} logged raw control characters"
        assert codes[name] == code, (name, stdout[-2000:], stderr)
        if code:
            assert len(stderr.splitlines()) == 1 and stderr.startswith("rivc edge: error: ")
            assert says in stderr, (name, stderr)
        else:
            assert not stderr and says in stdout, (name, stdout[-2000:])
    assert "malformed reply" in logs["undecodable"][0]
    assert {t: n >= 3 for (_, t), n in learner.turns.items()} == {P.Hello: True, P.Ready: True}
    base = peak[edges["undecodable"][0].pid]
    worst = max(peak.values())
    print(f"\nedges VmHWM: {base:.1f} MiB without a policy, at most {worst:.1f} MiB; all "
          f"{len(edges)} ended within {took:.1f} s")
    assert worst <= base + 64, {n: peak[p.pid] for n, (p, _, _) in edges.items()}


# --------------------------------------------------------------------- 3. CURVE identity
def test_a_listed_key_cannot_claim_another_edges_id(tmp_path, reap):
    """test_network.py::test_only_listed_keys_connect covers a key not in edges/; here robot-b's
    key, which is listed, claims robot-a's id: refused with ``identity``, and the learner goes
    on to finish the run with the real robot-a."""
    keys = tmp_path / "keys"
    subprocess.run([sys.executable, "-m", "rivc.cli", "keys", str(keys), "--edges", "robot-a",
                    "robot-b"], check=True, capture_output=True, timeout=60)
    port, out = free_port(), tmp_path / "net"
    serve = reap(start("serve", *TINY, "--iterations", 1, "--edges", 1, "--keys", keys,
                       "--bind", f"tcp://127.0.0.1:{port}", "--out", out))
    curve = ["--server-key", keys / "server.key", "--max-episodes", 2]
    liar = subprocess.run([sys.executable, "-m", "rivc.cli", "edge", "--connect",
                           f"tcp://127.0.0.1:{port}", "--horizon", "20", "--edge-id", "robot-a",
                           "--key", str(keys / "robot-b.key_secret"), *map(str, curve),
                           "--timeout", "2", "--give-up", "30"],
                          capture_output=True, text=True, timeout=90)
    no_traceback(liar.stdout, liar.stderr)
    assert liar.returncode == 1 and "identity" in liar.stderr, liar
    assert "robot-b" in liar.stderr and len(liar.stderr.splitlines()) == 1
    assert serve.poll() is None and not (out / "metrics.jsonl").exists()
    good = reap(edge(port, "robot-a", "--key", keys / "robot-a.key_secret", *curve))
    assert wait(serve) == 0
    assert wait(good, 60) == 0
    rows = read_metrics(out)
    assert len(rows) == 1 and set(rows[0]["rejected"]) == {"identity"}
    assert list(rows[0]["samples_per_edge"]) == ["robot-a"]


# ------------------------------------------ 4. every field of each request, on a live socket
@pytest.fixture(scope="module")
def live_learner(tmp_path_factory):
    """A learner inside its first iteration: its only edge is this test's raw DEALER, which
    is handed the episodes and delivers none (bar what a test's samples happen to fit), so the
    learner serves the hostile messages for as long as the tests take; then a good edge
    finishes the run."""
    port = free_port()
    out = tmp_path_factory.mktemp("fields") / "net"
    log = open(out.parent / "serve.log", "w+")
    serve = start("serve", *TINY, "--iterations", 2, "--edges", 1, "--max-transitions", 50,
                  "--episode-timeout", 2, "--bind", f"tcp://127.0.0.1:{port}", "--out", out,
                  log=log)
    ctx = zmq.Context()
    good = None
    try:
        sock, session = raw_client(ctx, port, "hostile")
        yield sock, serve, session
        assert serve.poll() is None
        good = edge(port, "good", "--max-episodes", 4, "--give-up", 3)
        assert wait(serve) == 0
        assert wait(good, 60) == 0
    finally:
        for proc in (serve, good):
            if proc is not None and proc.poll() is None:
                proc.kill()
        ctx.destroy(linger=0)
    rows = read_metrics(out)
    assert len(rows) == 2 and sum(sum(r["rejected"].values()) for r in rows) >= 40
    text = read_back(log)  # and closes it
    no_traceback(text)
    assert not any(c in text for c in "\x00\x1b\r\x7f")  # the log escapes what peers sent


def nested(depth: int):
    return [nested(depth - 1)] if depth else 0


DELETE = object()
"""Remove the field instead of replacing it."""
HOSTILE_VALUES = st.one_of(
    st.sampled_from([DELETE, None, True, 0, -1, 2**64 - 1, -2**63, 2**53 + 1, math.nan,
                     math.inf, -math.inf, -0.0, 1e308, "", "\x00\x1b[2J\r\n\x7f", "é" * 70,
                     "x" * 100_000, b"", b"\xff" * 10, [], {}, {"a": {"b": {"c": [1]}}},
                     list(range(5000)), [math.nan] * 3, [[]], nested(200), {"": None}]),
    st.integers(-2**63, 2**64 - 1), st.floats(), st.text(max_size=12), st.binary(max_size=12),
    st.lists(st.integers(-2**63, 2**63 - 1), max_size=4),
    st.dictionaries(st.text(max_size=4), st.integers(-9, 9), max_size=3))


def paths(wire: dict, prefix=()) -> list[tuple]:
    """Every field of a message, nested maps (capabilities, arrays) included."""
    out = []
    for key, value in wire.items():
        out.append((*prefix, key))
        if isinstance(value, dict):
            out += paths(value, (*prefix, key))
    return out


def replaced(wire: dict, path: tuple, value) -> bytes:
    wire = msgpack.unpackb(msgpack.packb(wire))  # a deep copy
    inner = wire
    for key in path[:-1]:
        inner = inner[key]
    if value is DELETE:
        del inner[path[-1]]
    else:
        inner[path[-1]] = value
    return msgpack.packb(wire, use_bin_type=True)


def requests(session: str) -> dict[str, dict]:
    """A well-formed request of each type the learner accepts, on the wire."""
    msgs = {"hello": P.Hello(edge_id="hostile", capabilities=CAPS),
            "ready": P.Ready(edge_id="hostile", session=session),
            "get_policy": P.GetPolicy(version=0),
            "samples": bad_samples(session)}
    return {name: msgpack.unpackb(encode(m)) for name, m in msgs.items()}


LEGITIMATE = (P.Welcome, P.Wait, P.Assign, P.Policy, P.Ack)


def test_the_unaltered_requests_are_answered(live_learner):
    """The requests the hypothesis tests alter one field of are themselves well-formed: one
    field away from a legitimate answer (the samples: episode 0, if this connection holds
    it)."""
    sock, serve, session = live_learner
    want = {"hello": (P.Welcome,), "ready": (P.Assign, P.Wait), "get_policy": (P.Policy,),
            "samples": (P.Ack, P.Error)}
    for kind, wire in requests(session).items():
        sock.send(msgpack.packb(wire))
        assert sock.poll(20_000), "the learner stopped answering"
        reply = decode(sock.recv())
        assert isinstance(reply, want[kind]), (kind, reply)
        assert not isinstance(reply, P.Error) or reply.code == "not_assigned", reply


@pytest.mark.parametrize("kind", ["hello", "ready", "get_policy", "samples"])
@settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_each_field_replaced_by_a_hostile_value(live_learner, kind, data):
    sock, serve, session = live_learner
    wire = requests(session)[kind]
    path = data.draw(st.sampled_from(paths(wire)), label="field")
    frame = replaced(wire, path, data.draw(HOSTILE_VALUES, label="value"))
    try:
        decode(frame)
        expected = None
    except P.ProtocolError as e:
        expected = e.code
    sock.send(frame)
    assert sock.poll(20_000), "the learner stopped answering"
    reply = decode(sock.recv())
    event(f"{type(reply).__name__} {getattr(reply, 'code', '')}".strip())
    if expected is not None:  # refused by its declaration: the same code comes back
        assert isinstance(reply, P.Error) and reply.code == expected, reply
    else:  # well-formed: refused for what it says, or answered
        assert isinstance(reply, (P.Error, *LEGITIMATE)), reply
        assert not isinstance(reply, P.Error) or reply.code != "internal", reply
    assert serve.poll() is None
