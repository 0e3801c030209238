"""Learner and edges as separate processes over real ZeroMQ sockets on 127.0.0.1."""

import os
import signal
import socket
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rivc.edge.protocol import SCHEMA_VERSION, decode, encode, pack_array
from rivc.run import read_metrics

TINY = ["--preset", "tiny", "--horizon", "20"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(*args, log=None):
    return subprocess.Popen([sys.executable, "-m", "rivc.cli", *map(str, args)],
                            stdout=log or subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def edge(port, name, *extra):
    return start("edge", "--connect", f"tcp://127.0.0.1:{port}", "--horizon", "20",
                 "--edge-id", name, "--timeout", "2", "--give-up", "20", *extra)


CAPS = {"env": "CartPole-v1", "horizon": 20, "obs_shape": [4], "obs_dtype": "float32",
        "n_actions": 2, "runtimes": ["snn"]}


def raw_client(ctx, port, edge_id):
    """A bare DEALER that has said hello as ``edge_id`` (for ghosts and hostile peers)."""
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(f"tcp://127.0.0.1:{port}")
    sock.send(encode({"type": "hello", "edge_id": edge_id, "capabilities": CAPS}))
    assert sock.poll(60_000) and decode(sock.recv())["type"] == "welcome"
    return sock


def wait(proc, timeout=180):
    try:
        return proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()


def in_process(tmp_path, iterations):
    out = tmp_path / "local"
    subprocess.run([sys.executable, "-m", "rivc.cli", "train", *TINY, "--iterations",
                    str(iterations), "--out", str(out), "--quiet"], check=True, timeout=180)
    return read_metrics(out)


def test_two_edges_equal_the_in_process_run(tmp_path):
    port = free_port()
    out = tmp_path / "net"
    serve = start("serve", *TINY, "--iterations", 3, "--edges", 2,
                  "--bind", f"tcp://127.0.0.1:{port}", "--out", out)
    edges = [edge(port, "a"), edge(port, "b")]
    assert wait(serve) == 0
    for e in edges:
        wait(e, 60)
    net, local = read_metrics(out), in_process(tmp_path, 3)
    assert [r["samples"] for r in net] == [r["samples"] for r in local]
    assert [r["reward_mean"] for r in net] == [r["reward_mean"] for r in local]
    assert all(r["edges_connected"] == 2 for r in net)
    assert sum(sum(r["samples_per_edge"].values()) for r in net) == sum(r["samples"] for r in net)
    assert all(r["bytes_in"] > 0 and r["bytes_out"] > 0 for r in net)


def test_an_edge_that_vanishes_mid_iteration(tmp_path):
    """One edge takes an episode and disappears (like SIGKILL); another is SIGKILLed for
    real; the episodes are reassigned and the run equals the in-process one."""
    port = free_port()
    out = tmp_path / "net"
    serve = start("serve", *TINY, "--iterations", 3, "--edges", 2, "--episode-timeout", 2,
                  "--bind", f"tcp://127.0.0.1:{port}", "--out", out)
    ctx = zmq.Context()
    ghost = raw_client(ctx, port, "ghost")
    victim = edge(port, "victim")
    good = edge(port, "good")
    reply = {"type": "wait"}
    deadline = time.monotonic() + 60
    while reply["type"] != "assign" and time.monotonic() < deadline:
        ghost.send(encode({"type": "ready", "edge_id": "ghost"}))
        assert ghost.poll(10_000)
        reply = decode(ghost.recv())
    assert reply["type"] == "assign"  # the ghost holds an episode and never returns it
    ghost.close(0)
    time.sleep(1.0)
    victim.send_signal(signal.SIGKILL)
    assert wait(serve) == 0
    wait(good, 60)
    ctx.term()
    net, local = read_metrics(out), in_process(tmp_path, 3)
    assert [r["samples"] for r in net] == [r["samples"] for r in local]  # none lost, none twice
    assert [r["reward_mean"] for r in net] == [r["reward_mean"] for r in local]
    assert sum(r["reassigned"] for r in net) >= 1


def test_learner_killed_and_resumed(tmp_path):
    port = free_port()
    out = tmp_path / "net"
    args = ["--bind", f"tcp://127.0.0.1:{port}", "--edges", "1"]
    serve = start("serve", *TINY, "--iterations", 6, "--out", out, *args)
    e = edge(port, "a")
    deadline = time.monotonic() + 120
    while len(read_metrics(out)) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    serve.send_signal(signal.SIGKILL)
    serve.wait()
    done = len(read_metrics(out))
    assert 2 <= done < 6
    serve = start("serve", "--resume", out, *args)
    assert wait(serve) == 0
    wait(e, 60)
    assert [r["iteration"] for r in read_metrics(out)] == list(range(6))


def test_only_listed_keys_connect(tmp_path):
    keys = tmp_path / "keys"
    subprocess.run([sys.executable, "-m", "rivc.cli", "keys", str(keys), "--edges", "good"],
                   check=True, capture_output=True, timeout=60)
    stranger = tmp_path / "stranger"
    subprocess.run([sys.executable, "-m", "rivc.cli", "keys", str(stranger), "--edges", "bad"],
                   check=True, capture_output=True, timeout=60)
    port = free_port()
    out = tmp_path / "net"
    serve = start("serve", *TINY, "--iterations", 1, "--edges", 1, "--keys", keys,
                  "--bind", f"tcp://127.0.0.1:{port}", "--out", out)
    bad = edge(port, "bad", "--key", stranger / "bad.key_secret", "--server-key",
               keys / "server.key", "--give-up", "6")
    assert wait(bad, 60) == 0  # gave up: never answered
    assert not (out / "metrics.jsonl").exists()
    good = edge(port, "good", "--key", keys / "good.key_secret", "--server-key",
                keys / "server.key")
    assert wait(serve) == 0
    wait(good, 60)
    assert len(read_metrics(out)) == 1


def test_binding_beyond_loopback_without_keys_is_refused(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "rivc.cli", "serve", *TINY,
                           "--bind", "tcp://0.0.0.0:5999", "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0 and "refusing to bind" in proc.stderr


@pytest.fixture(scope="module")
def learner_with_edge(tmp_path_factory):
    port = free_port()
    out = tmp_path_factory.mktemp("hostile") / "net"
    serve = start("serve", *TINY, "--iterations", 3, "--edges", 2, "--max-transitions", 50,
                  "--bind", f"tcp://127.0.0.1:{port}", "--out", out)
    ctx = zmq.Context()
    sock = raw_client(ctx, port, "hostile")
    good = edge(port, "good")
    yield sock, serve, out
    assert wait(serve) == 0  # ... and the well-behaved edge finished the run
    wait(good, 60)
    assert len(read_metrics(out)) == 3
    rows = read_metrics(out)
    assert sum(sum(r["rejected"].values()) for r in rows) >= 6  # every bad message counted
    assert sum(r["stale"] for r in rows) >= 1 and sum(r["duplicates"] for r in rows) >= 1
    assert sum(r["policy_transfer_s"] for r in rows) > 0
    sock.close(0)
    ctx.term()


def ask(sock, frame: bytes) -> dict:
    sock.send(frame)
    assert sock.poll(20_000), "the learner stopped answering"
    return decode(sock.recv())


def bad_samples(**arrays):
    base = dict(obs=np.zeros((2, 4), np.float32), actions=np.zeros(2, np.int64),
                rewards=np.ones(2, np.float32), next_obs=np.zeros((2, 4), np.float32),
                terminated=np.zeros(2, bool), truncated=np.zeros(2, bool))
    base.update(arrays)
    return encode({"type": "samples", "edge_id": "hostile", "version": 0, "seq": 1000,
                   "episode_ids": [0], "returns": [2.0], "lengths": [2],
                   **{k: pack_array(v) for k, v in base.items()}})


@pytest.mark.parametrize("frame,code", [
    (b"\x93\x01", "malformed"),
    (msgpack.packb({"v": SCHEMA_VERSION + 7, "type": "hello"}), "schema_version"),
    (msgpack.packb({"v": SCHEMA_VERSION, "type": "rm -rf"}), "unknown_type"),
    (bad_samples(obs=np.full((2, 4), np.nan, np.float32)), "non_finite"),
    (bad_samples(actions=np.array([0, 5])), "bad_action"),
    (bad_samples(obs=np.zeros((60, 4), np.float32), actions=np.zeros(60, np.int64),
                 rewards=np.ones(60, np.float32), next_obs=np.zeros((60, 4), np.float32),
                 terminated=np.zeros(60, bool), truncated=np.zeros(60, bool)), "too_many"),
])
def test_hostile_messages_get_error_replies(learner_with_edge, frame, code):
    sock, serve, _ = learner_with_edge
    reply = ask(sock, frame)
    assert reply["type"] == "error" and reply["code"] == code
    assert serve.poll() is None


def test_forged_stale_and_resent_batches(learner_with_edge):
    sock, serve, _ = learner_with_edge
    forged = bad_samples()  # well-formed, version 0, episode 0: never given to this edge
    reply = ask(sock, forged)
    if reply["type"] == "error":
        assert reply["code"] == "not_assigned"
    stale = decode(forged)
    stale.update(version=-5, seq=2000)
    first, again = ask(sock, encode(stale)), ask(sock, encode(stale))
    assert first == {"v": SCHEMA_VERSION, "type": "ack", "seq": 2000, "duplicate": False}
    assert again["type"] == "ack" and again["duplicate"] is True  # stored once: never
    assert serve.poll() is None


@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.binary(max_size=200))
def test_random_frames_get_error_replies(learner_with_edge, frame):
    sock, serve, _ = learner_with_edge
    reply = ask(sock, frame)
    assert reply["type"] in ("error", "welcome", "wait", "assign", "ack", "policy")
    assert serve.poll() is None


def test_an_image_task_over_the_network_equals_the_in_process_run(tmp_path):
    """PanTilt-v0 frames (uint8 [3, 84, 84], ~0.4 MB an episode) go up from a real edge with
    nuisance options; the learner trains the CNN on them exactly as in one process."""
    port = free_port()
    cfg = ["--preset", "tiny", "--env", "PanTilt-v0", "--horizon", "6", "--convs", "4x8s4",
           "--hidden", "8", "--episodes", "2", "--epochs", "1", "--reward-scale", "0.02",
           "--env-options", "noise=3", "clutter=4"]
    serve = start("serve", *cfg, "--iterations", 2, "--edges", 1,
                  "--bind", f"tcp://127.0.0.1:{port}", "--out", tmp_path / "net")
    e = start("edge", "--connect", f"tcp://127.0.0.1:{port}", "--env", "PanTilt-v0",
              "--horizon", "6", "--env-options", "noise=3", "clutter=4", "--edge-id", "cam",
              "--timeout", "5", "--give-up", "20")
    assert wait(serve) == 0
    wait(e, 60)
    subprocess.run([sys.executable, "-m", "rivc.cli", "train", *cfg, "--iterations", "2",
                    "--out", str(tmp_path / "local"), "--quiet"], check=True, timeout=180)
    net, local = read_metrics(tmp_path / "net"), read_metrics(tmp_path / "local")
    assert [r["samples"] for r in net] == [r["samples"] for r in local] == [12, 12]
    assert [r["reward_mean"] for r in net] == [r["reward_mean"] for r in local]
    assert net[-1]["bytes_in"] > 12 * 2 * 3 * 84 * 84  # the frames really went over the wire
