"""Issue 11, PointCloud2 fuzz: any message gives points or a clear InputError, nothing else.

Random layouts (fields, datatypes, endianness, padding, organised clouds, wrong sizes,
duplicates) go through decode_xyz and then the Preprocessor; a valid layout must decode to the
exact values a per-point struct reference gives.
"""

import struct
import time

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hotfloc_core.errors import InputError
from hotfloc_core.io.pointcloud2 import DATATYPES, FLOAT32, FLOAT64, decode_xyz, encode_xyz
from hotfloc_core.preprocess import Preprocessor

STRUCT_CHARS = {1: 'b', 2: 'B', 3: 'h', 4: 'H', 5: 'i', 6: 'I', 7: 'f', 8: 'd'}
PRE = Preprocessor(voxel_size_m=0.5, min_points=1, max_input_points=100_000)
SPECIAL = [0.0, 1.0, -1.0, 1e4, -1e4, float('nan'), float('inf'), float('-inf'), 1e30]


def _value(datatype, draw):
    if datatype in (FLOAT32, FLOAT64):
        return draw(st.one_of(st.sampled_from(SPECIAL),
                              st.floats(-1e5, 1e5, width=32 if datatype == FLOAT32 else 64)))
    char, size = DATATYPES[datatype]
    lo, hi = np.iinfo(np.dtype(char)).min, np.iinfo(np.dtype(char)).max
    return draw(st.integers(lo, hi))


@st.composite
def layouts(draw):
    """A valid PointCloud2 layout and its reference points, before any corruption."""
    names = draw(st.permutations(['x', 'y', 'z', 'intensity', 'ring', 't']))
    keep = [n for n in names if n in 'xyz' or draw(st.booleans())]
    fields, offset = [], 0
    for n in keep:
        dt = draw(st.sampled_from(sorted(DATATYPES)))
        offset += draw(st.integers(0, 3))          # padding between fields
        fields.append((n, offset, dt, 1))
        offset += DATATYPES[dt][1]
    point_step = offset + draw(st.integers(0, 8))  # trailing padding
    width, height = draw(st.integers(0, 6)), draw(st.integers(1, 3))
    row_step = width * point_step + draw(st.integers(0, 5))
    big = draw(st.booleans())
    data = bytearray(row_step * height)
    ref = np.zeros((width * height, 3), dtype=np.float32)
    order = '>' if big else '<'
    for r in range(height):
        for c in range(width):
            base = r * row_step + c * point_step
            for name, off, dt, _ in fields:
                v = _value(dt, draw)
                struct.pack_into(order + STRUCT_CHARS[dt], data, base + off, v)
                if name in 'xyz':
                    got = struct.unpack_from(order + STRUCT_CHARS[dt], data, base + off)[0]
                    ref[r * width + c, 'xyz'.index(name)] = np.float32(got)
    msg = dict(fields=fields, data=bytes(data), point_step=point_step, row_step=row_step,
               width=width, height=height, is_bigendian=big)
    return msg, ref


@st.composite
def corrupted(draw):
    msg, _ = draw(layouts())
    kind = draw(st.sampled_from(['drop', 'dup', 'row_step', 'data', 'point_step', 'datatype',
                                 'count', 'width', 'negative', 'nonint']))
    m = dict(msg)
    f = list(m['fields'])
    if kind == 'drop':
        m['fields'] = [x for x in f if x[0] != draw(st.sampled_from('xyz'))]
    elif kind == 'dup':
        m['fields'] = f + [draw(st.sampled_from(f))]
    elif kind == 'row_step':
        m['row_step'] = max(0, m['row_step'] + draw(st.integers(-20, 20).filter(bool)))
    elif kind == 'data':
        cut = draw(st.integers(-10, 10).filter(bool))
        m['data'] = m['data'][:cut] if cut < 0 else m['data'] + b'\0' * cut
    elif kind == 'point_step':
        m['point_step'] = draw(st.integers(0, max(0, m['point_step'] - 1)))
    elif kind == 'datatype':
        i = draw(st.integers(0, len(f) - 1))
        f[i] = (f[i][0], f[i][1], draw(st.sampled_from([0, 9, 255, -1])), 1)
        m['fields'] = f
    elif kind == 'count':
        i = draw(st.integers(0, len(f) - 1))
        f[i] = (f[i][0], f[i][1], f[i][2], draw(st.integers(2, 5)))
        m['fields'] = f
    elif kind == 'width':
        m['width'] = m['width'] + draw(st.integers(1, 3))
    elif kind == 'negative':
        m['height'] = -1
    else:
        m['fields'] = [('x', 'zero', 7, 1)] + f
    return m


def _pipeline(msg):
    """decode then preprocess; returns points or None (empty); only InputError may escape."""
    pts = decode_xyz(**msg)
    assert pts.dtype == np.float32 and pts.shape == (msg['width'] * msg['height'], 3)
    try:
        out = PRE(pts)
    except InputError:
        return None
    assert np.isfinite(out).all()
    return out


@settings(max_examples=150, deadline=2000, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(layouts())
def test_valid_layouts_decode_exactly(case):
    msg, ref = case
    pts = decode_xyz(**msg)
    np.testing.assert_array_equal(pts, ref)
    _pipeline(msg)


@settings(max_examples=150, deadline=2000, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(corrupted())
def test_corrupted_layouts_raise_input_error_or_decode(msg):
    try:
        _pipeline(msg)
    except InputError as exc:
        assert str(exc)


def test_named_edge_cases():
    one = {k: v for k, v in encode_xyz(np.array([[1.0, 2.0, 3.0]])).items() if k != 'is_dense'}
    assert decode_xyz(**one).shape == (1, 3)
    nan = {k: v for k, v in encode_xyz(np.full((10, 3), np.nan)).items() if k != 'is_dense'}
    assert _pipeline(nan) is None
    far = np.random.default_rng(0).normal(size=(100, 3)) + [10_000.0, 0.0, 0.0]
    far_msg = {k: v for k, v in encode_xyz(far).items() if k != 'is_dense'}
    assert _pipeline(far_msg) is None          # all beyond the crop radius: empty, not a crash


def test_two_million_points_decode_and_preprocess_fast():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-40, 40, (2_000_000, 3)).astype(np.float32)
    msg = {k: v for k, v in encode_xyz(pts).items() if k != 'is_dense'}
    t0 = time.perf_counter()
    decoded = decode_xyz(**msg)
    out = Preprocessor()(decoded)
    elapsed = time.perf_counter() - t0
    np.testing.assert_array_equal(decoded, pts)
    assert out.shape == (20000, 3)
    assert elapsed < 10.0, f'2 M points took {elapsed:.1f} s'
