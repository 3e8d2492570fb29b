"""Property-based fuzzing of every decoder: nothing but ProtocolError may escape, whatever the bytes.

Three generators per message kind, several thousand cases each: random bytes, byte-level mutations of a valid
encoding (flips, truncation, insertion), and structural mutations (one field replaced by a random msgpack
value, or an array field's dtype / shape / buffer corrupted).
"""

from __future__ import annotations

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rbpose.proto import ProtocolError
from tests.proto.factories import examples

EXAMPLES = examples()
NAMES = sorted(EXAMPLES)
N = 1000  # per generator per example: 3 generators x >= 1 example -> several thousand cases per kind
SETTINGS = settings(max_examples=N, deadline=None, suppress_health_check=list(HealthCheck), database=None)

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=64),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=10,
)


def _decode(cls, data: bytes) -> None:
    try:
        msg = cls.decode(data)
    except ProtocolError:
        return
    # Whatever decodes must be a valid message that encodes again.
    cls.decode(msg.encode())


@pytest.mark.parametrize("name", NAMES)
@SETTINGS
@given(data=st.binary(max_size=2048))
def test_random_bytes(name, data):
    _decode(type(EXAMPLES[name]), data)


@pytest.mark.parametrize("name", NAMES)
@SETTINGS
@given(st.data())
def test_byte_mutations(name, data):
    msg = EXAMPLES[name]
    raw = bytearray(msg.encode())
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "truncate", "insert"]))
        if not raw:
            break
        i = data.draw(st.integers(0, len(raw) - 1))
        if op == "flip":
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "truncate":
            del raw[i:]
        else:
            raw[i:i] = data.draw(st.binary(min_size=1, max_size=16))
    _decode(type(msg), bytes(raw))


@pytest.mark.parametrize("name", NAMES)
@SETTINGS
@given(st.data())
def test_field_mutations(name, data):
    msg = EXAMPLES[name]
    d = msg.to_wire()
    d["k"], d["v"] = msg.KIND, 1
    key = data.draw(st.sampled_from(sorted(d)))
    value = d[key]
    if isinstance(value, dict) and {"dtype", "shape", "data"} <= set(value):
        part = data.draw(st.sampled_from(["dtype", "shape", "data", "whole"]))
        value = dict(value)
        if part == "dtype":
            value["dtype"] = data.draw(st.sampled_from(["<f2", "<f4", "<f8", "<i4", "|u1", ">f4", "O", "<U4"]))
        elif part == "shape":
            value["shape"] = data.draw(st.lists(st.integers(-2, 5000), max_size=4))
        elif part == "data":
            value["data"] = data.draw(st.binary(max_size=256))
        else:
            value = data.draw(msgpack_values)
        d[key] = value
    else:
        d[key] = data.draw(msgpack_values)
    _decode(type(msg), msgpack.packb(d, use_bin_type=True))
