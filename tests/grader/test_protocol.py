"""The JSON protocol: round trips, and everything a hostile peer might send is refused."""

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


ONE = np.float64(1.0).tobytes()          # 1.0 as float64, little-endian


def arr(offset=0, dtype="float64", shape=(1,), **extra):
    return {"__ndarray__": offset, "dtype": dtype, "shape": list(shape), **extra}


@pytest.mark.parametrize("tree,attached", [
    ({"__ndarray__": [1.0], "dtype": "float64", "shape": [1]}, b""),   # decimal lists: no more
    ({"__ndarray__": [1.0], "dtype": "float64", "shape": [1]}, ONE),
    (arr(None), ONE), (arr(1.0), ONE), (arr(True), ONE), (arr(-1), ONE + ONE),
    (arr(dtype="object"), ONE), (arr(dtype=["float64"]), ONE),
    (arr(), b""),                                   # no attachments at all
    (arr(shape=[2]), ONE),                          # more bytes than there are
    (arr(1), ONE),                                  # past the end
    (arr(extra=1), ONE),
    ({"__ndarray__": 0, "dtype": "float64"}, ONE),
    ({"__ndarray__": 0, "dtype": "float64", "shape": 1}, ONE),
    (arr(shape=[1.0]), ONE), (arr(shape=[True]), ONE), (arr(shape=[-1, 0]), b""),
    (arr(shape=[0] * (p.MAX_NDIM + 1)), b""),
    (arr(shape=[2 ** 62, 2 ** 62]), ONE),
    (arr(dtype="bool", shape=[2]), b"\x01\x02"),   # a bool byte of 2
    ([arr(), arr()], ONE),                          # the same bytes decoded twice
    ([arr(dtype="uint8", shape=[8]), arr()], ONE),  # overlapping arrays
    ({"__tuple__": 5}, b""),
])
def test_malformed_tagged_values_are_refused(tree, attached):
    with pytest.raises(p.ProtocolError):
        p.from_tree(tree, attachments=attached)
    with pytest.raises(p.ProtocolError):
        p.from_tree([tree], 1 << 16, 1 << 10, attached)     # the budgeted walk too
    with pytest.raises(p.ProtocolError):
        p.decode_value(p.dumps({"x": [tree]}) + p.SEPARATOR + attached)


def test_arrays_travel_as_their_bytes_and_decode_to_writable_native_copies():
    value = np.linspace(-1.0, 1.0, 1400).reshape(700, 2)
    data = p.encode_value({"a": value, "b": [value[0], (np.arange(3), True)]})
    assert len(data) < 8 * value.size + 300          # 8 bytes a float64, not ~19 characters
    back = p.decode_value(data)
    assert back["a"].tobytes() == value.tobytes() and back["a"].flags.writeable
    assert back["b"][0].tolist() == value[0].tolist() and back["b"][1][0].tolist() == [0, 1, 2]
    frame = bytearray(data)
    back["a"][0, 0] = 7.0                              # a copy, not a view of the frame
    assert bytes(frame) == data
    nan = p.decode_value(p.encode_value(np.array([np.nan, -0.0, np.inf, 5e-324])))
    assert np.isnan(nan[0]) and np.signbit(nan[1]) and nan[2] == np.inf and nan[3] == 5e-324
    assert p.decode_value(p.encode_value(np.array([True, False, True]))).tolist() == [True, False, True]
    assert p.SEPARATOR not in p.encode_value({"t": "\x00 in a string", "n": [1, 2.5]})


def test_an_array_counts_its_elements_against_the_budget_before_decoding():
    tree, attached = p.loads_frame(p.encode_value([np.zeros(5000)]))
    assert p.from_tree(tree, 5002, 10, attached)[0].shape == (5000,)  # the list, the array, its elements
    with pytest.raises(p.TooComplex):
        p.from_tree(tree, 4000, 10, attached)
    with pytest.raises(p.TooComplex):   # a shape announcing more than the budget: before its bytes
        p.from_tree([arr(shape=[10 ** 9])], 1 << 16, 10, b"")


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
