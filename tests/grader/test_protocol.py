"""The JSON protocol: round trips, and everything a hostile peer might send is refused."""

import base64
import json
import math

import numpy as np
import pytest

from server.grader import protocol as p


@pytest.mark.parametrize("value", [
    np.arange(6).reshape(2, 3), np.ones(3, ">f8"), np.array([True, False]), np.zeros((0, 4)),
    np.array(3.5), np.arange(4, dtype=np.uint8),
])
def test_arrays_round_trip_with_dtype_and_shape(value):
    back = p.decode_value(p.encode_value(value))
    assert type(back) is np.ndarray and back.shape == value.shape
    assert back.dtype == value.dtype.newbyteorder("=") and np.array_equal(back, value)


def test_plain_values_round_trip():
    value = {"a": [1, 2.5, None, True, "x"], "t": (1, (2, 3)), "n": np.int64(4), "f": np.float32(0.5)}
    back = p.decode_value(p.encode_value(value))
    assert back == {"a": [1, 2.5, None, True, "x"], "t": (1, (2, 3)), "n": 4, "f": 0.5}
    assert isinstance(back["t"], tuple)


def test_nan_and_infinity_survive():
    back = p.decode_value(p.encode_value([math.nan, math.inf, -math.inf]))
    assert math.isnan(back[0]) and back[1:] == [math.inf, -math.inf]


def b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


ONE = b64(np.float64(1.0).tobytes())     # 1.0 as float64, little-endian, as base64


def arr(data=ONE, dtype="float64", shape=(1,), **extra):
    return {"__ndarray__": data, "dtype": dtype, "shape": list(shape), **extra}


@pytest.mark.parametrize("tree", [
    {"__ndarray__": [1.0], "dtype": "float64", "shape": [1]},      # decimal lists: no more
    arr(None), arr(1.0), arr(True), arr(0), arr(b64(b"")),
    arr(dtype="object"), arr(dtype=["float64"]),
    arr(shape=[2]),                                 # fewer bytes than the shape implies
    arr(ONE + ONE),                                 # more
    arr(b64(b"\0" * 7)),                           # one byte short, still 12 characters
    arr("AAAAAAAAAAA="[:-1] + "A"),                 # the padding moved: 9 bytes for 8
    arr("AAAA AAAAAA="), arr("AAAAAAAAAA!="), arr("AAAAAAAA\nAA="),   # not strict base64
    arr(extra=1),
    {"__ndarray__": ONE, "dtype": "float64"},
    {"__ndarray__": ONE, "dtype": "float64", "shape": 1},
    arr(shape=[1.0]), arr(shape=[True]), arr(b64(b""), shape=[-1, 0]),
    arr(b64(b""), shape=[0] * (p.MAX_NDIM + 1)),
    arr(shape=[2 ** 62, 2 ** 62]),
    arr(b64(b"\x01\x02"), dtype="bool", shape=[2]),   # a bool byte of 2
    {"__tuple__": 5},
])
def test_malformed_tagged_values_are_refused(tree):
    with pytest.raises(p.ProtocolError):
        p.from_tree(tree)
    with pytest.raises(p.ProtocolError):
        p.from_tree([tree], 1 << 16, 1 << 10)     # the budgeted walk too
    with pytest.raises(p.ProtocolError):
        p.decode_value(p.dumps({"x": [tree]}))


def test_arrays_travel_as_their_bytes_and_decode_to_writable_native_copies():
    value = np.linspace(-1.0, 1.0, 1400).reshape(700, 2)
    data = p.encode_value({"a": value, "b": [value[0], (np.arange(3), True)]})
    assert len(data) < 8 * 4 / 3 * value.size + 300   # ≈ 11 characters a float64, not ≈ 19
    json.loads(data)                                   # and the frame is plain JSON
    back = p.decode_value(data)
    assert back["a"].tobytes() == value.tobytes() and back["a"].flags.writeable
    assert back["b"][0].tolist() == value[0].tolist() and back["b"][1][0].tolist() == [0, 1, 2]
    back["a"][0, 0] = 7.0                              # a copy of its own
    assert p.decode_value(data)["a"][0, 0] == -1.0
    nan = p.decode_value(p.encode_value(np.array([np.nan, -0.0, np.inf, 5e-324])))
    assert np.isnan(nan[0]) and np.signbit(nan[1]) and nan[2] == np.inf and nan[3] == 5e-324
    assert p.decode_value(p.encode_value(np.array([True, False, True]))).tolist() == [True, False, True]
    strided = np.arange(12.0).reshape(3, 4)[:, ::2].T   # neither C-ordered nor contiguous
    assert p.decode_value(p.encode_value(strided)).tolist() == strided.tolist()
    for n in range(5):                                 # every padding length, empty included
        assert p.decode_value(p.encode_value(np.arange(n, dtype=np.uint8))).tolist() == list(range(n))


def test_an_array_counts_its_elements_against_the_budget_before_decoding():
    tree = p.loads(p.encode_value([np.zeros(5000)]))
    assert p.from_tree(tree, 5002, 10)[0].shape == (5000,)  # the list, the array, its elements
    with pytest.raises(p.TooComplex):
        p.from_tree(tree, 4000, 10)
    with pytest.raises(p.TooComplex):   # a shape announcing more than the budget: before its data
        p.from_tree([arr(shape=[10 ** 9])], 1 << 16, 10)


def test_nesting_depth_is_capped_both_ways():
    deep = []
    for _ in range(p.MAX_DEPTH + 5):
        deep = [deep]
    with pytest.raises(p.ProtocolError):
        p.to_tree(deep)
    with pytest.raises(p.ProtocolError):
        p.from_tree(deep)
    with pytest.raises(p.ProtocolError):
        p.loads(b"[" * 200_000 + b"]" * 200_000)


def test_unencodable_values_are_refused():
    for value in (object(), 1j, {1: 2}, {"__ndarray__": 1}, np.array([object()]), 10**5000):
        with pytest.raises(p.ProtocolError):
            p.encode_value(value)


def test_frame_cap_is_checked_from_the_header(tmp_path):
    import os
    r, w = os.pipe()
    os.write(w, p.HEADER.pack(1 << 31))
    with pytest.raises(p.FrameTooLarge):
        p.read_frame(r, 1 << 20)
    os.close(r)
    os.close(w)
