import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rivc.edge.protocol import (
    SCHEMA_VERSION,
    EnvSpec,
    ProtocolError,
    decode,
    encode,
    pack_array,
    validate_samples,
)

SPEC = EnvSpec(obs_shape=(4,), obs_dtype="float32", n_actions=2)


def samples(n=3, **changes):
    arrays = dict(obs=np.zeros((n, 4), np.float32), actions=np.zeros(n, np.int64),
                  rewards=np.ones(n, np.float32), next_obs=np.ones((n, 4), np.float32),
                  terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))
    arrays.update(changes)
    return {"type": "samples", "edge_id": "e1", "version": 4, "seq": 0,
            **{k: pack_array(v) for k, v in arrays.items()}}


def test_round_trip():
    msg = decode(encode(samples()))
    t = validate_samples(msg, SPEC, max_transitions=10)
    assert len(t) == 3 and t.policy_version.tolist() == [4, 4, 4]
    assert t.obs.dtype == np.float32 and t.obs.shape == (3, 4)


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
        validate_samples(decode(encode(samples(**change))), SPEC, max_transitions=10)
    assert e.value.code == code


def test_oversized_batch():
    with pytest.raises(ProtocolError) as e:
        validate_samples(decode(encode(samples(n=11))), SPEC, max_transitions=10)
    assert e.value.code == "too_many"


def test_wrong_schema_version_and_type():
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb({"v": SCHEMA_VERSION + 1, "type": "hello"}))
    assert e.value.code == "schema_version"
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb({"v": SCHEMA_VERSION, "type": "format_disk"}))
    assert e.value.code == "unknown_type"


def test_truncated_frame():
    frame = encode(samples())
    with pytest.raises(ProtocolError) as e:
        decode(frame[: len(frame) // 2])
    assert e.value.code == "malformed"


def test_array_whose_bytes_do_not_fit_its_shape():
    msg = samples()
    msg["obs"] = {"dtype": "float32", "shape": [3, 4], "data": b"\x00" * 7}
    with pytest.raises(ProtocolError) as e:
        validate_samples(decode(encode(msg)), SPEC, max_transitions=10)
    assert e.value.code == "bad_shape"
    msg["obs"] = {"dtype": "object", "shape": [1], "data": b"\x00" * 8}
    with pytest.raises(ProtocolError) as e:
        validate_samples(decode(encode(msg)), SPEC, max_transitions=10)
    assert e.value.code == "bad_dtype"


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
    try:
        validate_samples(msg, SPEC, max_transitions=10)
    except ProtocolError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["obs", "actions", "rewards", "next_obs", "terminated",
                                        "truncated", "version"]),
                       st.one_of(st.integers(-2**63, 2**63 - 1), st.binary(max_size=16),
                                 st.text(max_size=8), st.none(), st.floats())))
def test_random_sample_fields_raise_only_protocol_errors(fields):
    msg = {**samples(), **fields}
    try:
        validate_samples(decode(encode(msg)), SPEC, max_transitions=10)
    except ProtocolError:
        pass
