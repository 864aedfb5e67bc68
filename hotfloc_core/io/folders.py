"""Folder datasets: ``DIR/submaps/*.npy|.pcd|.ply|.bin`` plus ``DIR/poses.csv``.

poses.csv has the header ``file,stamp_ns,x,y,z,qx,qy,qz,qw``; each row gives T_map_body of one
submap (translation metres, quaternion x, y, z, w). ``file`` is relative to ``DIR/submaps``
(``DIR`` is tried too). Submap files hold body-frame points in metres.
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import make_transform, quat_to_matrix

log = logging.getLogger(__name__)

POSES_HEADER = ['file', 'stamp_ns', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw']
CLOUD_SUFFIXES = ('.npy', '.pcd', '.ply', '.bin')


@dataclass
class FolderRow:
    """One poses.csv row: submap file, stamp (ns) and T_map_body (4, 4) float64."""

    path: Path
    stamp_ns: int
    T_map_body: np.ndarray


def is_folder_dataset(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and (p / 'poses.csv').is_file()


def read_poses_csv(root: str | Path) -> list[FolderRow]:
    """Rows of ``root/poses.csv`` in file order; InputError on a bad header or value."""
    root = Path(root)
    csv_path = root / 'poses.csv'
    if not csv_path.is_file():
        raise InputError(f'{root}: not a folder dataset (no poses.csv); expected '
                         f'submaps/ and poses.csv with header {",".join(POSES_HEADER)}')
    rows = []
    with csv_path.open(newline='') as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        if header != POSES_HEADER:
            raise InputError(f'{csv_path}: header {header} is not {POSES_HEADER}')
        for line_no, rec in enumerate(reader, start=2):
            if not rec or all(not c.strip() for c in rec):
                continue
            if len(rec) != len(POSES_HEADER):
                raise InputError(f'{csv_path}:{line_no}: {len(rec)} columns, expected 9')
            try:
                stamp = int(rec[1])
                vals = np.array([float(v) for v in rec[2:]])
            except ValueError as exc:
                raise InputError(f'{csv_path}:{line_no}: {exc}') from exc
            if not np.isfinite(vals).all() or np.linalg.norm(vals[3:]) < 1e-9:
                raise InputError(f'{csv_path}:{line_no}: non-finite value or zero quaternion')
            T = make_transform(quat_to_matrix(vals[3:]), vals[:3])
            rows.append(FolderRow(_resolve(root, rec[0].strip()), stamp, T))
    return rows


def _resolve(root: Path, name: str) -> Path:
    for candidate in (root / 'submaps' / name, root / name):
        if candidate.is_file():
            return candidate
    raise InputError(f'{root}/poses.csv names {name!r}, found neither in submaps/ nor in {root}')


def load_cloud(path: str | Path) -> np.ndarray:
    """Points of one submap file as (N, 3) float32 (.npy, .pcd, .ply, KITTI .bin float32 x4)."""
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix == '.npy':
            arr = np.load(p, allow_pickle=False)
        elif suffix == '.bin':
            raw = np.fromfile(p, dtype='<f4')
            if raw.size % 4:
                raise InputError(f'{p}: KITTI .bin size {raw.size * 4} B is not a multiple of 16')
            arr = raw.reshape(-1, 4)
        elif suffix == '.pcd':
            from hotfloc_core.io.pcd import read_pcd

            arr = read_pcd(p)
        elif suffix == '.ply':
            arr = _load_open3d(p)
        else:
            raise InputError(f'{p}: unsupported submap format {suffix!r} '
                             f'(use one of {CLOUD_SUFFIXES})')
    except (OSError, ValueError) as exc:
        raise InputError(f'{p}: cannot read submap: {exc}') from exc
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise InputError(f'{p}: expected an (N, >=3) point array, got shape {arr.shape}')
    return np.ascontiguousarray(arr[:, :3], dtype=np.float32)


def _load_open3d(path: Path) -> np.ndarray:
    import open3d as o3d

    if not path.is_file():
        raise InputError(f'{path}: no such file')
    cloud = o3d.io.read_point_cloud(str(path))
    return np.asarray(cloud.points)


def iter_folder(root: str | Path) -> Iterator[tuple[Path, int, np.ndarray, np.ndarray]]:
    """Yield ``(file, stamp_ns, points (N, 3) float32, T_map_body (4, 4))`` in poses.csv order."""
    for row in read_poses_csv(root):
        yield row.path, row.stamp_ns, load_cloud(row.path), row.T_map_body


def write_folder_dataset(root: str | Path, clouds: list[np.ndarray], poses: list[np.ndarray],
                         stamps_ns: list[int]) -> Path:
    """Write ``root/submaps/NNNNNN.npy`` and ``root/poses.csv`` (T_map_body per submap)."""
    from hotfloc_core.geometry import matrix_to_quat

    root = Path(root)
    (root / 'submaps').mkdir(parents=True, exist_ok=True)
    with (root / 'poses.csv').open('w', newline='') as fh:
        writer = csv.writer(fh)
        writer.writerow(POSES_HEADER)
        for i, (pts, T, stamp) in enumerate(zip(clouds, poses, stamps_ns)):
            name = f'{i:06d}.npy'
            np.save(root / 'submaps' / name, np.asarray(pts, dtype=np.float32))
            q = matrix_to_quat(T[:3, :3])
            writer.writerow([name, int(stamp), *(f'{v:.9g}' for v in T[:3, 3]),
                             *(f'{v:.12g}' for v in q)])
    return root
