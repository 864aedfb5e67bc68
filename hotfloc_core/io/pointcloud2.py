"""sensor_msgs/PointCloud2 bytes <-> numpy, pure numpy and duck-typed (no ROS import).

Works with rclpy messages, rosbags messages and mcap_ros2 messages: a field is either a
``(name, offset, datatype, count)`` tuple or any object with those attributes. The decoder makes
one strided numpy view over the buffer (no per-point Python loop), so 2 M points decode in
milliseconds.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from hotfloc_core.errors import InputError

# sensor_msgs/PointField datatype constants -> numpy type character and size in bytes.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPES: dict[int, tuple[str, int]] = {
    INT8: ('i1', 1), UINT8: ('u1', 1), INT16: ('i2', 2), UINT16: ('u2', 2),
    INT32: ('i4', 4), UINT32: ('u4', 4), FLOAT32: ('f4', 4), FLOAT64: ('f8', 8),
}
XYZ = ('x', 'y', 'z')


def _field_tuple(field: Any) -> tuple[str, int, int, int]:
    if isinstance(field, (tuple, list)):
        if len(field) != 4:
            raise InputError(f'PointCloud2 field {field!r}: expected (name, offset, datatype, '
                             'count)')
        name, offset, datatype, count = field
    else:
        try:
            name, offset = field.name, field.offset
            datatype, count = field.datatype, field.count
        except AttributeError as exc:
            raise InputError(f'PointCloud2 field {field!r} lacks name/offset/datatype/count') \
                from exc
    try:
        return str(name), int(offset), int(datatype), int(count)
    except (TypeError, ValueError) as exc:
        raise InputError(f'PointCloud2 field {field!r}: non-integer offset/datatype/count') \
            from exc


def _as_bytes(data: Any) -> np.ndarray:
    """Message ``data`` (bytes, bytearray, memoryview, array.array, list, ndarray) -> uint8."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype != np.uint8 else data.reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, dtype=np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast('B'), dtype=np.uint8)
    except TypeError:
        return np.asarray(data, dtype=np.uint8).reshape(-1)


def decode_xyz(fields: Sequence[Any], data: bytes | np.ndarray, point_step: int, row_step: int,
               width: int, height: int, is_bigendian: bool) -> np.ndarray:
    """Decode the x, y, z fields of a PointCloud2 into (width*height, 3) float32 metres.

    Any datatype (INT8..FLOAT64), either endianness, padded point_step, organised clouds
    (height > 1, rows may be padded: row_step >= width*point_step). NaN/inf are kept (the
    preprocessor drops them). Raises InputError on missing/duplicate fields or bad sizes.
    """
    width, height, point_step, row_step = int(width), int(height), int(point_step), int(row_step)
    if min(width, height, point_step, row_step) < 0:
        raise InputError(f'PointCloud2 has negative sizes (width {width}, height {height}, '
                         f'point_step {point_step}, row_step {row_step})')
    table = [_field_tuple(f) for f in fields]
    names = [t[0] for t in table]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise InputError(f'PointCloud2 has duplicate fields {dupes} (fields: {names})')
    by_name = {t[0]: t for t in table}
    missing = [n for n in XYZ if n not in by_name]
    if missing:
        raise InputError(f'PointCloud2 lacks field(s) {missing}; fields present: {names}')
    order = '>' if is_bigendian else '<'
    formats, offsets = [], []
    for n in XYZ:
        _, offset, datatype, count = by_name[n]
        if datatype not in DATATYPES:
            raise InputError(f'PointCloud2 field {n!r} has unknown datatype {datatype} '
                             '(expected 1..8)')
        if count not in (0, 1):
            raise InputError(f'PointCloud2 field {n!r} has count {count}; expected 1')
        char, size = DATATYPES[datatype]
        if offset < 0 or offset + size > point_step:
            raise InputError(f'PointCloud2 field {n!r} (offset {offset}, {size} bytes) does '
                             f'not fit in point_step {point_step}')
        formats.append(order + char)
        offsets.append(offset)
    n_points = width * height
    if n_points == 0:
        return np.zeros((0, 3), dtype=np.float32)
    if row_step < width * point_step:
        raise InputError(f'PointCloud2 row_step {row_step} < width {width} * point_step '
                         f'{point_step}')
    buf = _as_bytes(data)
    expected = row_step * height
    if buf.size != expected:
        raise InputError(f'PointCloud2 data has {buf.size} bytes, expected row_step {row_step} '
                         f'* height {height} = {expected}')
    dtype = np.dtype({'names': list(XYZ), 'formats': formats, 'offsets': offsets,
                      'itemsize': point_step})
    view = np.ndarray(shape=(height, width), dtype=dtype, buffer=buf,
                      strides=(row_step, point_step))
    out = np.empty((n_points, 3), dtype=np.float32)
    for axis, n in enumerate(XYZ):
        out[:, axis] = view[n].reshape(-1)
    return out


def decode_pointcloud2(msg: Any) -> np.ndarray:
    """(N, 3) float32 x/y/z of any PointCloud2-like message object (see decode_xyz)."""
    try:
        args = (msg.fields, msg.data, msg.point_step, msg.row_step, msg.width, msg.height,
                msg.is_bigendian)
    except AttributeError as exc:
        raise InputError(f'not a PointCloud2 message: {type(msg).__name__} ({exc})') from exc
    return decode_xyz(*args)


def encode_xyz(points: np.ndarray) -> dict[str, Any]:
    """(N, 3) points -> PointCloud2 field values: an unorganised little-endian float32 xyz cloud.

    Returns ``fields`` as (name, offset, datatype, count) tuples and ``data`` as a uint8 array;
    writers turn ``fields`` into their own PointField type.
    """
    pts = np.ascontiguousarray(np.asarray(points, dtype='<f4').reshape(-1, 3))
    n = pts.shape[0]
    return {
        'height': 1, 'width': n,
        'fields': [(name, 4 * i, FLOAT32, 1) for i, name in enumerate(XYZ)],
        'is_bigendian': False, 'point_step': 12, 'row_step': 12 * n,
        'data': pts.view(np.uint8).reshape(-1).copy(),
        'is_dense': bool(np.isfinite(pts).all()),
    }
