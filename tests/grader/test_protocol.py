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


@pytest.mark.parametrize("tree", [
    {"__ndarray__": ["1"], "dtype": "float64", "shape": [1]},
    {"__ndarray__": [None], "dtype": "float64", "shape": [1]},
    {"__ndarray__": [[1]], "dtype": "float64", "shape": [1]},
    {"__ndarray__": [10**30], "dtype": "int64", "shape": [1]},
    {"__ndarray__": [1], "dtype": "object", "shape": [1]},
    {"__ndarray__": [1, 2], "dtype": "float64", "shape": [3]},
    {"__ndarray__": [], "dtype": "float64", "shape": [-1, 0]},
    {"__ndarray__": [1], "dtype": "float64", "shape": [1], "extra": 1},
    {"__tuple__": 5},
])
def test_malformed_tagged_values_are_refused(tree):
    with pytest.raises(p.ProtocolError):
        p.from_tree(tree)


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
