import re
from pathlib import Path

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rivc import protocol as P
from rivc.protocol import SCHEMA_VERSION, ProtocolError, decode, encode, pack_array, to_transitions

TASK = dict(obs_shape=(4,), obs_dtype="float32", n_actions=2, max_transitions=10)
HASH = "ab" * 32


def samples(n=3, **changes):
    arrays = dict(obs=np.zeros((n, 4), np.float32), actions=np.zeros(n, np.int64),
                  rewards=np.ones(n, np.float32), final_obs=np.ones((1, 4), np.float32),
                  terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))
    arrays.update(changes)
    return P.Samples(edge_id="e1", session="abc", version=4, seq=0, episode_ids=[0],
                     returns=[float(n)], lengths=[n],
                     **{k: pack_array(v) for k, v in arrays.items()})


def raw(**fields) -> bytes:
    return msgpack.packb({"v": SCHEMA_VERSION, **fields}, use_bin_type=True)


def test_round_trip():
    msg = decode(encode(samples()))
    assert isinstance(msg, P.Samples) and msg.version == 4
    t = to_transitions(msg, **TASK)
    assert len(t) == 3 and t.policy_version.tolist() == [4, 4, 4]
    assert t.obs.dtype == np.float32 and t.obs.shape == (3, 4)


def test_the_wire_is_a_plain_msgpack_map():
    wire = msgpack.unpackb(encode(P.Wait(seconds=0.5)))
    assert wire == {"type": "wait", "v": SCHEMA_VERSION, "seconds": 0.5}


@pytest.mark.parametrize("change,code", [
    ({"obs": np.full((3, 4), np.nan, np.float32)}, "non_finite"),
    ({"rewards": np.array([1, np.inf, 1], np.float32)}, "non_finite"),
    ({"actions": np.array([0, 2, 1])}, "bad_action"),
    ({"actions": np.array([0, -1, 1])}, "bad_action"),
    ({"obs": np.zeros((3, 5), np.float32)}, "bad_shape"),
    ({"obs": np.zeros((3, 4), np.float64)}, "bad_shape"),
    ({"terminated": np.zeros(2, bool)}, "bad_shape"),
])
def test_bad_samples_are_rejected(change, code):
    with pytest.raises(ProtocolError) as e:
        to_transitions(decode(encode(samples(**change))), **TASK)
    assert e.value.code == code


def test_oversized_batch():
    with pytest.raises(ProtocolError) as e:
        to_transitions(decode(encode(samples(n=11))), **TASK)
    assert e.value.code == "too_many"


@pytest.mark.parametrize("frame,code", [
    (msgpack.packb({"v": SCHEMA_VERSION + 1, "type": "hello"}), "schema_version"),
    (msgpack.packb({"v": 2**63, "type": "hello"}), "schema_version"),
    (msgpack.packb({"v": True, "type": "wait", "seconds": 1}), "schema_version"),
    (raw(type="format_disk"), "unknown_type"),
    (raw(type=["hello"]), "unknown_type"),
    (raw(type={"a": 1}), "unknown_type"),
    (raw(type="wait", seconds=float("nan")), "bad_field"),
    (raw(type="wait", seconds=1e9), "bad_field"),
    (raw(type="wait", seconds=1, extra=1), "bad_field"),
    (raw(type="ready", edge_id="a\nforged line", session="ab"), "bad_field"),
    (raw(type="ready", edge_id="x" * 65, session="ab"), "bad_field"),
    (raw(type="get_policy", version=2**63), "bad_field"),
    (raw(type="get_policy", version="2"), "bad_field"),
    (raw(type="get_policy", version=True), "bad_field"),
    (raw(type="hello", edge_id="e", capabilities={"env": "CartPole-v1", "horizon": 100,
                                                  "obs_shape": [4.7], "obs_dtype": "float32",
                                                  "n_actions": 2, "runtimes": []}), "bad_field"),
    (raw(type="hello", edge_id="e", capabilities={"env": "CartPole-v1", "horizon": 100,
                                                  "obs_shape": [4], "obs_dtype": "float32",
                                                  "n_actions": float("inf"), "runtimes": []}),
     "bad_field"),
    (raw(type="hello", edge_id="e", capabilities={"env": "CartPole-v1", "horizon": 100,
                                                  "obs_shape": [4], "obs_dtype": "float32",
                                                  "n_actions": "2", "runtimes": []}),
     "bad_field"),
    (raw(type="assign", version=0, policy_hash=HASH, runtime="rivc-snn", beta=1.0,
         episode_ids=list(range(100_000)), episode_seeds=[], action_seeds=[]), "bad_field"),
    (b"\x91" * 100_000, "malformed"),
    (b"\xc1", "malformed"),
])
def test_hostile_frames_get_a_code(frame, code):
    with pytest.raises(ProtocolError) as e:
        decode(frame)
    assert e.value.code == code


def test_truncated_frame():
    frame = encode(samples())
    with pytest.raises(ProtocolError) as e:
        decode(frame[: len(frame) // 2])
    assert e.value.code == "malformed"


def test_array_whose_bytes_do_not_fit_its_shape():
    msg = msgspec.structs.replace(samples(), obs=P.Array(dtype="float32", shape=[3, 4],
                                                         data=b"\x00" * 7))
    with pytest.raises(ProtocolError) as e:
        to_transitions(decode(encode(msg)), **TASK)
    assert e.value.code == "bad_shape"
    wire = msgpack.unpackb(encode(samples()))
    wire["obs"] = {"dtype": "object", "shape": [1], "data": b"\x00" * 8}
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb(wire))
    assert e.value.code == "bad_field"


def test_frame_size_limit():
    with pytest.raises(ProtocolError) as e:
        decode(b"\x00" * 101, max_bytes=100)
    assert e.value.code == "too_large"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=512))
def test_random_frames_raise_only_protocol_errors(frame):
    try:
        msg = decode(frame)
    except ProtocolError:
        return
    if isinstance(msg, P.Samples):
        try:
            to_transitions(msg, **TASK)
        except ProtocolError:
            pass


INT64 = st.integers(-2**63, 2**63 - 1)
VALUES = st.one_of(st.integers(-2**63, 2**64 - 1), st.binary(max_size=16), st.text(max_size=8),
                   st.none(), st.floats(), st.booleans(), st.lists(INT64, max_size=3),
                   st.dictionaries(st.text(max_size=3), INT64, max_size=2))


def _valid(cls) -> dict:
    examples = {
        P.Hello: P.Hello(edge_id="e", capabilities=P.Capabilities(
            env="CartPole-v1", horizon=100, obs_shape=[4], obs_dtype="float32", n_actions=2,
            runtimes=["rivc-snn"])),
        P.Welcome: P.Welcome(session="ab", max_transitions=10),
        P.Ready: P.Ready(edge_id="e", session="ab"),
        P.Assign: P.Assign(version=1, policy_hash=HASH, runtime="rivc-snn", beta=1.0,
                           episode_ids=[0], episode_seeds=[1], action_seeds=[2]),
        P.Wait: P.Wait(seconds=0.1),
        P.GetPolicy: P.GetPolicy(version=1),
        P.Policy: P.Policy(version=1, hash=HASH, runtime="rivc-snn", artifact=b"x", beta=1.0),
        P.Samples: samples(),
        P.Ack: P.Ack(seq=1, duplicate=False),
        P.Error: P.Error(code="x", message="y"),
    }
    return msgpack.unpackb(encode(examples[cls]))


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(P.MESSAGES), st.data())
def test_every_field_of_every_message_survives_hostile_values(cls, data):
    wire = _valid(cls)
    fields = sorted(set(wire) - {"type"})
    for name in data.draw(st.lists(st.sampled_from(fields), min_size=1, max_size=3)):
        wire[name] = data.draw(VALUES)
    try:
        msg = decode(msgpack.packb(wire, use_bin_type=True))
    except ProtocolError:
        return
    assert isinstance(msg, cls)
    if isinstance(msg, P.Samples):
        try:
            to_transitions(msg, **TASK)
        except ProtocolError:
            pass


def test_protocol_document_matches_the_declarations():
    doc = Path(__file__).parents[2] / "docs" / "protocol.md"
    assert doc.read_text() == P.schema_markdown() + "\n", \
        "docs/protocol.md is stale: python -m rivc.protocol > docs/protocol.md"
    for cls in P.MESSAGES:
        for name in cls.__struct_fields__:
            if name != "v":
                assert re.search(rf"\| `{name}` \|", doc.read_text())


@pytest.mark.parametrize("endpoint,ok", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.0.0.1:99999", False), ("junk", False),
    ("tcp://127.0.0.1", False), ("http://127.0.0.1:80", False), ("ipc:///tmp/x", True)])
def test_endpoints(endpoint, ok):
    if ok:
        assert P.check_endpoint(endpoint, bind=False) == endpoint
    else:
        with pytest.raises(ValueError):
            P.check_endpoint(endpoint, bind=False)


def test_next_obs_is_rebuilt_from_each_frame_sent_once():
    """Two episodes of 2 and 1 steps: next_obs is the next step's obs within an episode and
    the episode's final observation at its end."""
    obs = np.array([[0, 0, 0, 1], [0, 0, 0, 2], [0, 0, 0, 5]], np.float32)
    final = np.array([[0, 0, 0, 3], [0, 0, 0, 6]], np.float32)
    msg = P.Samples(edge_id="e1", session="abc", version=4, seq=0, episode_ids=[0, 1],
                    returns=[2.0, 1.0], lengths=[2, 1],
                    **{k: pack_array(v) for k, v in dict(
                        obs=obs, actions=np.zeros(3, np.int64), rewards=np.ones(3, np.float32),
                        terminated=np.array([False, True, False]),
                        truncated=np.array([False, False, True]), final_obs=final).items()})
    t = to_transitions(msg, **TASK)
    assert t.next_obs[:, 3].tolist() == [2, 3, 6]
    assert t.obs[:, 3].tolist() == [1, 2, 5]
    # and the edge's packing gives back the same message arrays
    packed = P.pack_samples(t, [2, 1])
    assert np.array_equal(P.unpack_array(packed["final_obs"], "final_obs"), final)


@pytest.mark.parametrize("lengths, final_rows, code", [
    ([2], 1, "bad_field"),        # lengths sum to 2, three rows
    ([1, 1, 1], 2, "bad_shape"),  # three episodes, two final observations
])
def test_lengths_and_final_obs_must_match_the_rows(lengths, final_rows, code):
    msg = samples(3, final_obs=np.ones((final_rows, 4), np.float32))
    msg = P.Samples(**{**{f: getattr(msg, f) for f in msg.__struct_fields__},
                       "lengths": lengths, "returns": [1.0] * len(lengths),
                       "episode_ids": list(range(len(lengths)))})
    with pytest.raises(ProtocolError) as e:
        to_transitions(msg, **TASK)
    assert e.value.code == code
