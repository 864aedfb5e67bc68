"""PCD v0.7 files: ascii and binary read with numpy (any field order, extra fields ignored),
binary_compressed through Open3D; a writer for tests and conversions."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hotfloc_core.errors import InputError

_PCD_TYPES = {('F', 4): '<f4', ('F', 8): '<f8', ('I', 1): 'i1', ('I', 2): '<i2', ('I', 4): '<i4',
              ('I', 8): '<i8', ('U', 1): 'u1', ('U', 2): '<u2', ('U', 4): '<u4', ('U', 8): '<u8'}


def read_pcd(path: str | Path) -> np.ndarray:
    """x, y, z of a .pcd file (ascii or binary, any extra fields) as (N, 3) float32;
    binary_compressed goes through Open3D. InputError on a bad header or short data."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(f'{p}: cannot read: {exc}') from exc
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b'\n', pos)
        if end < 0:
            raise InputError(f'{p}: PCD header has no DATA line')
        line = raw[pos:end].decode('ascii', 'replace').strip()
        pos = end + 1
        if not line or line.startswith('#'):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == 'DATA':
            break
    try:
        names = header['FIELDS']
        sizes = [int(v) for v in header['SIZE']]
        types = [t.upper() for t in header['TYPE']]
        counts = [int(v) for v in header.get('COUNT', ['1'] * len(names))]
        n = int(header['POINTS'][0]) if 'POINTS' in header else \
            int(header['WIDTH'][0]) * int(header.get('HEIGHT', ['1'])[0])
        data = header['DATA'][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise InputError(f'{p}: bad PCD header ({exc})') from exc
    if not {'x', 'y', 'z'} <= set(names):
        raise InputError(f'{p}: PCD fields {names} lack x, y, z')
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise InputError(f'{p}: PCD FIELDS/SIZE/TYPE/COUNT lengths differ')
    if data == 'binary_compressed':
        import open3d as o3d

        return np.ascontiguousarray(o3d.io.read_point_cloud(str(p)).points, dtype=np.float32)
    cols, off = {}, 0
    for name, count in zip(names, counts):
        cols[name] = off
        off += count
    if data == 'ascii':
        text = raw[pos:].decode('ascii', 'replace').split()
        if len(text) < n * off:
            raise InputError(f'{p}: PCD ascii data has {len(text)} values, expected {n * off}')
        try:
            arr = np.asarray(text[:n * off], dtype=np.float64).reshape(n, off)
        except ValueError as exc:
            raise InputError(f'{p}: PCD ascii data: {exc}') from exc
        pts = arr[:, [cols['x'], cols['y'], cols['z']]]
    elif data == 'binary':
        try:
            dtype = np.dtype([(nm, _PCD_TYPES[(t, s)], (c,)) for nm, s, t, c in
                              zip(names, sizes, types, counts)])
        except KeyError as exc:
            raise InputError(f'{p}: unsupported PCD field type {exc}') from exc
        if len(raw) - pos < n * dtype.itemsize:
            raise InputError(f'{p}: PCD binary data is {len(raw) - pos} B, expected '
                             f'{n * dtype.itemsize} B for {n} points')
        rec = np.frombuffer(raw, dtype=dtype, count=n, offset=pos)
        pts = np.stack([rec[c][:, 0] for c in ('x', 'y', 'z')], axis=1)
    else:
        raise InputError(f'{p}: unsupported PCD DATA {data!r}')
    pts = np.asarray(pts, dtype=np.float32)
    return pts[np.isfinite(pts).all(axis=1)]


def write_pcd(path: str | Path, points: np.ndarray, binary: bool = True,
              extra: dict[str, np.ndarray] | None = None) -> Path:
    """Write x y z [extra float fields] as a PCD v0.7 file (binary or ascii)."""
    p = Path(path)
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    extra = {k: np.asarray(v, dtype=np.float32).reshape(-1) for k, v in (extra or {}).items()}
    cols = np.column_stack([pts, *extra.values()]) if extra else pts
    names = ['x', 'y', 'z', *extra]
    k = len(names)
    head = ('# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n'
            f'FIELDS {" ".join(names)}\nSIZE {" ".join(["4"] * k)}\n'
            f'TYPE {" ".join(["F"] * k)}\nCOUNT {" ".join(["1"] * k)}\nWIDTH {len(cols)}\n'
            f'HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(cols)}\n'
            f'DATA {"binary" if binary else "ascii"}\n')
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open('wb') as fh:
        fh.write(head.encode('ascii'))
        if binary:
            fh.write(np.ascontiguousarray(cols, dtype='<f4').tobytes())
        else:
            np.savetxt(fh, cols, fmt='%.6f')
    return p


