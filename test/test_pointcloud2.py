from types import SimpleNamespace

import numpy as np
import pytest

from hotfloc_core.errors import InputError
from hotfloc_core.io.pointcloud2 import (
    DATATYPES,
    FLOAT32,
    FLOAT64,
    UINT8,
    decode_pointcloud2,
    decode_xyz,
    encode_xyz,
)


def _pack(points, datatype=FLOAT32, bigendian=False, pad=0, extra=True, height=1, row_pad=0):
    """Build a PointCloud2-like cloud with x, y, z of ``datatype`` plus an intensity byte."""
    char, size = DATATYPES[datatype]
    order = '>' if bigendian else '<'
    names = ['x', 'y', 'z'] + (['intensity'] if extra else [])
    formats = [order + char] * 3 + (['u1'] if extra else [])
    offsets = [0, size, 2 * size] + ([3 * size] if extra else [])
    point_step = 3 * size + (1 if extra else 0) + pad
    dt = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                   'itemsize': point_step})
    n = len(points)
    width = n // height
    rec = np.zeros(n, dtype=dt)
    for i, k in enumerate('xyz'):
        rec[k] = points[:, i]
    rows = rec.view(np.uint8).reshape(height, width * point_step)
    data = np.concatenate([rows, np.zeros((height, row_pad), np.uint8)], axis=1).reshape(-1)
    fields = [(nm, off, datatype if nm != 'intensity' else UINT8, 1)
              for nm, off in zip(names, offsets)]
    return dict(fields=fields, data=data.tobytes(), point_step=point_step,
                row_step=width * point_step + row_pad, width=width, height=height,
                is_bigendian=bigendian)


@pytest.mark.parametrize('datatype', sorted(DATATYPES))
@pytest.mark.parametrize('bigendian', [False, True])
def test_every_datatype_and_endianness(datatype, bigendian):
    pts = np.random.default_rng(datatype).integers(0, 100, (20, 3)).astype(np.float64)
    out = decode_xyz(**_pack(pts, datatype, bigendian))
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, pts.astype(np.float32))


def test_padding_organised_and_row_padding():
    pts = np.random.default_rng(0).normal(size=(24, 3))
    out = decode_xyz(**_pack(pts, FLOAT64, pad=5, height=4, row_pad=7))
    np.testing.assert_allclose(out, pts.astype(np.float32))


def test_nan_kept():
    pts = np.random.default_rng(1).normal(size=(10, 3))
    pts[3] = np.nan
    out = decode_xyz(**_pack(pts))
    assert np.isnan(out[3]).all() and np.isfinite(np.delete(out, 3, 0)).all()


def test_objects_with_attributes_and_array_data():
    pts = np.random.default_rng(2).normal(size=(7, 3)).astype(np.float32)
    enc = encode_xyz(pts)
    msg = SimpleNamespace(**{**enc, 'fields': [
        SimpleNamespace(name=n, offset=o, datatype=d, count=c) for n, o, d, c in enc['fields']]})
    np.testing.assert_array_equal(decode_pointcloud2(msg), pts)
    import array
    msg.data = array.array('B', enc['data'].tobytes())
    np.testing.assert_array_equal(decode_pointcloud2(msg), pts)


def test_encode_round_trip_and_empty():
    pts = np.random.default_rng(3).normal(size=(5, 3)).astype(np.float32)
    enc = encode_xyz(pts)
    assert enc['row_step'] == 60 and enc['is_dense']
    np.testing.assert_array_equal(decode_xyz(**{k: v for k, v in enc.items()
                                                if k != 'is_dense'}), pts)
    empty = {k: v for k, v in encode_xyz(np.zeros((0, 3))).items() if k != 'is_dense'}
    assert decode_xyz(**empty).shape == (0, 3)


def test_missing_field_message_lists_fields():
    c = _pack(np.zeros((4, 3)))
    c['fields'] = [f for f in c['fields'] if f[0] != 'z']
    with pytest.raises(InputError, match=r"lacks field\(s\) \['z'\].*intensity"):
        decode_xyz(**c)


def test_duplicate_fields():
    c = _pack(np.zeros((4, 3)))
    c['fields'] = c['fields'] + [('x', 0, FLOAT32, 1)]
    with pytest.raises(InputError, match='duplicate'):
        decode_xyz(**c)


@pytest.mark.parametrize('change', [
    {'row_step': 3}, {'point_step': 4}, {'width': 5}, {'data': b'\0' * 7},
    {'fields': [('x', 0, 99, 1), ('y', 4, 7, 1), ('z', 8, 7, 1)]},
    {'fields': [('x', 0, 7, 3), ('y', 4, 7, 1), ('z', 8, 7, 1)]},
])
def test_bad_sizes_raise(change):
    c = _pack(np.zeros((4, 3)))
    c.update(change)
    with pytest.raises(InputError):
        decode_xyz(**c)


def test_not_a_message():
    with pytest.raises(InputError, match='not a PointCloud2'):
        decode_pointcloud2(object())


def test_rclpy_message():
    from sensor_msgs.msg import PointCloud2, PointField

    pts = np.random.default_rng(4).normal(size=(9, 3)).astype(np.float32)
    e = encode_xyz(pts)
    msg = PointCloud2(height=1, width=9, is_bigendian=False, point_step=12, row_step=108,
                      data=e['data'].tobytes(), is_dense=True,
                      fields=[PointField(name=n, offset=o, datatype=d, count=c)
                              for n, o, d, c in e['fields']])
    np.testing.assert_array_equal(decode_pointcloud2(msg), pts)


def test_mcap_ros2_message(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from mcap_ros2.writer import Writer
    from rosbags.typesys import Stores, get_typestore

    text, _ = get_typestore(Stores.ROS2_JAZZY).generate_msgdef('sensor_msgs/msg/PointCloud2',
                                                                ros_version=2)
    pts = np.random.default_rng(5).normal(size=(6, 3)).astype(np.float32)
    e = encode_xyz(pts)
    with open(tmp_path / 'c.mcap', 'wb') as fh:
        w = Writer(fh)
        schema = w.register_msgdef('sensor_msgs/msg/PointCloud2', text)
        w.write_message('/submap', schema, {
            'header': {'stamp': {'sec': 1, 'nanosec': 2}, 'frame_id': 'base_link'},
            'height': 1, 'width': 6, 'is_bigendian': False, 'point_step': 12, 'row_step': 72,
            'fields': [{'name': n, 'offset': o, 'datatype': d, 'count': c}
                       for n, o, d, c in e['fields']],
            'data': e['data'].tobytes(), 'is_dense': True}, log_time=5, publish_time=5)
        w.finish()
    with open(tmp_path / 'c.mcap', 'rb') as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        (msg,) = [m for _, _, _, m in reader.iter_decoded_messages()]
    np.testing.assert_array_equal(decode_pointcloud2(msg), pts)
    from hotfloc_core.io import bags

    ((stamp, got),) = list(bags.read_clouds(tmp_path / 'c.mcap'))
    assert stamp == 1_000_000_002
    np.testing.assert_array_equal(got, pts)
