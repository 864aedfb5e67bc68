"""On-disk format of the map database (see docs/database.md): names, npy streaming, checksums.

A map is a directory holding ``manifest.json`` and one ``.npy`` file per array. Arrays are
streamed: a fixed-size npy header is reserved, rows are appended, and the header is rewritten
with the final shape at the end. Checksums are sha256 over each array's data bytes (the part
after the npy header); the manifest carries its own sha256 over its other keys.

Per-entry checksums (``entry_sums.npy``, (M, A) uint64, one column per array, listed in the
manifest's ``entry_sums`` key with its own whole-file sha256): the first 8 bytes (little
endian) of the sha256 of entry i's bytes in each array, so a damaged entry can be named.
Entry i's bytes are row i of the per-entry arrays, rows ``offsets[i]:offsets[i+1]`` of the
level arrays, and elements ``i`` and ``i+1`` of the offsets arrays (both of its bounds).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_NAME = 'hotfloc-map'
SCHEMA_VERSION = 1
MANIFEST = 'manifest.json'
ENTRY_SUMS = 'entry_sums.npy'
ENTRY_SUM_ALGORITHM = 'sha256-64'
NPY_HEADER_BYTES = 256
HASH_CHUNK_BYTES = 8 << 20

# Array name -> (dtype, row shape); level arrays are per level s (see level_array_specs).
BASE_ARRAYS: dict[str, tuple[str, tuple[int, ...]]] = {
    'poses': ('<f8', (4, 4)),
    'stamps': ('<i8', ()),
}


def level_array_specs(s: int, dim: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Arrays of pyramid level ``s`` (feature dim ``dim``): feats, xyz, parent, offsets."""
    return {
        f'level{s}_feats': ('<f2', (dim,)),
        f'level{s}_xyz': ('<f4', (3,)),
        f'level{s}_parent': ('<i8', ()),
        f'level{s}_offsets': ('<i8', ()),
    }


def all_array_specs(descriptor_dim: int, level_dims: list[int],
                    polar_map_shape: list[int] | tuple[int, ...] | None = None
                    ) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Every array of a map; ``polar_map`` (float16 (C, R, S) per entry: the polar branch's
    feature map for the yaw-aligned re-ranker) only for networks with the polar branch."""
    specs = {'global_desc': ('<f4', (int(descriptor_dim),)), **BASE_ARRAYS}
    if polar_map_shape:
        specs['polar_map'] = ('<f2', tuple(int(d) for d in polar_map_shape))
    for s, d in enumerate(level_dims):
        specs.update(level_array_specs(s, int(d)))
    return specs


def npy_header(dtype: str, shape: tuple[int, ...]) -> bytes:
    """npy v1.0 header padded to exactly NPY_HEADER_BYTES bytes."""
    text = f"{{'descr': '{dtype}', 'fortran_order': False, 'shape': {tuple(shape)!r}, }}"
    magic = b'\x93NUMPY\x01\x00'
    pad = NPY_HEADER_BYTES - len(magic) - 2 - len(text) - 1
    if pad < 0:
        raise ValueError(f'npy header for shape {shape} exceeds {NPY_HEADER_BYTES} bytes')
    body = (text + ' ' * pad + '\n').encode('latin1')
    return magic + len(body).to_bytes(2, 'little') + body


class ArrayStream:
    """Append-only writer of one .npy array (rows of ``row_shape``), hashing as it writes."""

    def __init__(self, path: Path, dtype: str, row_shape: tuple[int, ...]) -> None:
        self.path = path
        self.dtype = np.dtype(dtype)
        self.row_shape = tuple(row_shape)
        self.rows = 0
        self._sha = hashlib.sha256()
        self._fh = open(path, 'wb')  # noqa: SIM115 - closed in finish()/close()
        self._fh.write(b'\0' * NPY_HEADER_BYTES)

    def write(self, rows: np.ndarray) -> bytes:
        """Append rows; returns their bytes as written (for the per-entry checksum)."""
        arr = np.ascontiguousarray(rows, dtype=self.dtype)
        if arr.shape[1:] != self.row_shape:
            raise ValueError(f'{self.path.name}: rows of shape {arr.shape[1:]}, '
                             f'expected {self.row_shape}')
        data = arr.tobytes()
        self._fh.write(data)
        self._sha.update(data)
        self.rows += arr.shape[0]
        return data

    def finish(self) -> dict[str, Any]:
        """Write the final header, fsync, close; returns the manifest entry of the array."""
        shape = (self.rows, *self.row_shape)
        self._fh.seek(0)
        self._fh.write(npy_header(self.dtype.str, shape))
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        return {'file': self.path.name, 'dtype': self.dtype.str, 'shape': list(shape),
                'sha256': self._sha.hexdigest()}

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def entry_digest(data: Any) -> int:
    """Per-entry checksum: the first 8 bytes of sha256(data) as a little-endian uint64."""
    return int.from_bytes(hashlib.sha256(data).digest()[:8], 'little')


def level_of(name: str) -> int | None:
    """Pyramid level of a ``level{s}_*`` array name; None for the per-entry arrays."""
    return int(name[5:].split('_')[0]) if name.startswith('level') else None


def entry_row_ranges(name: str, entries: int, offsets: np.ndarray | None) -> np.ndarray:
    """(M, 2) int64 [start, stop) rows that entry i owns in array ``name``.

    ``offsets``: the array's level offsets (level arrays only; ignored otherwise)."""
    i = np.arange(entries, dtype=np.int64)
    if name.endswith('_offsets'):
        return np.stack([i, i + 2], axis=1)
    if level_of(name) is None:
        return np.stack([i, i + 1], axis=1)
    off = np.asarray(offsets, dtype=np.int64)
    return np.stack([off[:-1], off[1:]], axis=1)


def entry_sums_of(arr: np.ndarray, ranges: np.ndarray, skip: Any = ()) -> np.ndarray:
    """(M,) uint64 per-entry checksums of ``arr`` over row ``ranges``; 0 for ``skip`` entries
    and for ranges outside the array (a damaged offsets array)."""
    rows = arr.shape[0]
    row_bytes = arr.dtype.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
    flat = np.ascontiguousarray(arr).reshape(-1).view(np.uint8)
    out = np.zeros(len(ranges), dtype=np.uint64)
    skip = set(skip)
    for i, (a, b) in enumerate(ranges.tolist()):
        if i in skip or not 0 <= a <= b <= rows:
            continue
        out[i] = entry_digest(flat[a * row_bytes:b * row_bytes])
    return out


def data_sha256(path: Path, offset: int) -> str:
    """sha256 of a file's bytes after ``offset`` (read in chunks; no memory growth)."""
    sha = hashlib.sha256()
    with open(path, 'rb') as fh:
        fh.seek(offset)
        while chunk := fh.read(HASH_CHUNK_BYTES):
            sha.update(chunk)
    return sha.hexdigest()


def manifest_digest(manifest: dict[str, Any]) -> str:
    """sha256 of the canonical JSON of a manifest without its ``manifest_sha256`` key."""
    body = {k: v for k, v in manifest.items() if k != 'manifest_sha256'}
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def exchange_paths(a: Path, b: Path) -> bool:
    """Atomically swap two existing paths (Linux renameat2 RENAME_EXCHANGE); False if n/a."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6', use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0
