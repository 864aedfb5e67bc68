"""MapDatabase: open a map directory (memory-mapped), check it, and search it with faiss.

Format: docs/database.md and ``database_format.py``. Build one with
``database_writer.MapDatabaseWriter``. Opening checks the manifest (schema, its own checksum,
model fingerprint) and every array's header, dtype, shape and length; ``verify=True`` /
``verify()`` also checks the sha256 of every array's data.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hotfloc_core.database_format import (
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    all_array_specs,
    data_sha256,
    manifest_digest,
)
from hotfloc_core.errors import InputError, MapDatabaseError
from hotfloc_core.types import LevelFeatures

__all__ = ['MapDatabase']
log = logging.getLogger(__name__)
# faiss logs every SIMD variant it fails to load at INFO, which reads like an error.
logging.getLogger('faiss.loader').setLevel(logging.WARNING)


class MapDatabase:
    """A read-only, memory-mapped map: global descriptors, poses, stamps, per-level features."""

    def __init__(self, path: Path, manifest: dict[str, Any], arrays: dict[str, np.ndarray],
                 index: str = 'flat', ivf_threshold: int = 100_000, nprobe: int = 16) -> None:
        self.path = path
        self.manifest = manifest
        self._arrays = arrays
        self.level_dims: list[int] = [int(d) for d in manifest['level_dims']]
        self.descriptor_dim = int(manifest['descriptor_dim'])
        shape = manifest.get('polar_map_shape')
        self.polar_map_shape: tuple[int, ...] | None = tuple(shape) if shape else None
        self.index_kind = 'flat'
        self._index = self._build_index(index, ivf_threshold, nprobe)

    # ---- opening -------------------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, expected_fingerprint: str | None = None,
             verify: bool = False, index: str = 'flat', ivf_threshold: int = 100_000,
             nprobe: int = 16) -> MapDatabase:
        """Open and check a map; MapDatabaseError names what is wrong and what to do."""
        p = Path(path)
        manifest = read_manifest(p)
        fp = manifest['fingerprint']
        if expected_fingerprint is not None and fp != expected_fingerprint:
            raise MapDatabaseError(f'{p}: built with model {fp[:16]}, but the loaded model is '
                                   f'{expected_fingerprint[:16]}; rebuild the map with '
                                   '`hotfloc build-map` and these weights')
        arrays = _open_arrays(p, manifest)
        db = cls(p, manifest, arrays, index, ivf_threshold, nprobe)
        if verify:
            db.verify()
        return db

    @classmethod
    def from_config(cls, path: str | Path, retrieval_cfg, expected_fingerprint: str | None = None,
                    verify: bool = False) -> MapDatabase:
        """Open with the index options of a ``RetrievalConfig`` section."""
        return cls.open(path, expected_fingerprint, verify, index=retrieval_cfg.index,
                        ivf_threshold=retrieval_cfg.ivf_threshold,
                        nprobe=retrieval_cfg.ivf_nprobe)

    def verify(self) -> None:
        """Check the sha256 of every array (reads every byte); MapDatabaseError on mismatch."""
        bad = []
        for name, meta in self.manifest['arrays'].items():
            arr = self._arrays[name]
            if data_sha256(self.path / meta['file'], int(arr.offset)) != meta['sha256']:
                bad.append(meta['file'])
        if bad:
            raise MapDatabaseError(f'{self.path}: checksum mismatch in {", ".join(bad)}; the map '
                                   'is corrupt, rebuild it with `hotfloc build-map`')

    def _build_index(self, kind: str, ivf_threshold: int, nprobe: int) -> Any:
        import faiss

        desc = np.ascontiguousarray(self._arrays['global_desc'], dtype=np.float32)
        n, d = desc.shape
        if kind == 'ivf' and n >= ivf_threshold:
            # sqrt(n) lists trained on 40 samples per list keeps the k-means at open ~1 s at
            # 100k entries; nprobe lists are scanned per query (see docs/database.md).
            nlist = max(1, int(math.sqrt(n)))
            quantiser = faiss.IndexFlatIP(d)
            index = faiss.IndexIVFFlat(quantiser, d, nlist, faiss.METRIC_INNER_PRODUCT)
            rng = np.random.default_rng(0)
            sample = desc[np.sort(rng.choice(n, min(n, 40 * nlist), replace=False))]
            index.train(sample)
            index.add(desc)
            index.nprobe = nprobe
            self._quantiser = quantiser
            self.index_kind = f'ivf{nlist}'
            return index
        index = faiss.IndexFlatIP(d)
        index.add(desc)
        return index

    # ---- access ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.manifest['entries'])

    @property
    def fingerprint(self) -> str:
        return str(self.manifest['fingerprint'])

    @property
    def poses(self) -> np.ndarray:
        """(M, 4, 4) float64 T_map_body of every entry (memory-mapped, read-only)."""
        return self._arrays['poses']

    @property
    def stamps(self) -> np.ndarray:
        """(M,) int64 stamps, ns."""
        return self._arrays['stamps']

    @property
    def global_descriptors(self) -> np.ndarray:
        """(M, D) float32 unit-norm global descriptors (memory-mapped)."""
        return self._arrays['global_desc']

    def array(self, name: str) -> np.ndarray:
        return self._arrays[name]

    def _check_index(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f'entry {i} outside map of {len(self)} entries')
        return i

    def pose(self, i: int) -> np.ndarray:
        """T_map_body (4, 4) float64 of entry ``i`` (a copy)."""
        return np.array(self.poses[self._check_index(i)], dtype=np.float64)

    def stamp(self, i: int) -> int:
        return int(self.stamps[self._check_index(i)])

    def levels(self, i: int, device: str | torch.device = 'cpu') -> list[LevelFeatures]:
        """Local features of entry ``i``, fine -> coarse, float32 tensors, batch 0."""
        i = self._check_index(i)
        out = []
        for s in range(len(self.level_dims)):
            off = self._arrays[f'level{s}_offsets']
            a, b = int(off[i]), int(off[i + 1])
            xyz = torch.from_numpy(np.array(self._arrays[f'level{s}_xyz'][a:b], np.float32))
            feats = torch.from_numpy(np.array(self._arrays[f'level{s}_feats'][a:b], np.float32))
            parent = torch.from_numpy(np.array(self._arrays[f'level{s}_parent'][a:b], np.int64))
            batch = torch.zeros(b - a, dtype=torch.long)
            out.append(LevelFeatures(xyz, feats, parent, batch).to(device))
        return out

    def polar_maps(self, indices: Any) -> np.ndarray | None:
        """(k, C, R, S) float32 polar feature maps of entries ``indices``; None when the map was
        built by a network without the polar branch."""
        if self.polar_map_shape is None:
            return None
        idx = [self._check_index(i) for i in np.asarray(indices, dtype=np.int64).reshape(-1)]
        return np.asarray(self._arrays['polar_map'][idx], dtype=np.float32)

    def search(self, desc: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k entries by inner product with (D,) or (Q, D) descriptors.

        Returns (indices int64, scores float32) of shape (k,) or (Q, k), best first; k is
        clipped to the map size.
        """
        if hasattr(desc, 'detach'):
            desc = desc.detach().cpu().numpy()
        q = np.asarray(desc, dtype=np.float32)
        single = q.ndim == 1
        q = np.ascontiguousarray(q.reshape(1, -1) if single else q)
        if q.ndim != 2 or q.shape[1] != self.descriptor_dim:
            raise InputError(f'query descriptor shape {np.shape(desc)}; the map has dim '
                             f'{self.descriptor_dim}')
        if not np.isfinite(q).all():
            raise InputError('query descriptor has non-finite values')
        k = max(1, min(int(k), len(self)))
        scores, idx = self._index.search(q, k)
        idx, scores = idx.astype(np.int64), scores.astype(np.float32)
        return (idx[0], scores[0]) if single else (idx, scores)

    def summary(self) -> dict[str, Any]:
        """Entries, model fingerprint, sizes and source (for `hotfloc info`)."""
        m = self.manifest
        size = sum((self.path / a['file']).stat().st_size for a in m['arrays'].values())
        return {'path': str(self.path), 'entries': len(self), 'fingerprint': self.fingerprint,
                'descriptor_dim': self.descriptor_dim, 'level_dims': self.level_dims,
                'level_points': m['level_points'], 'size_bytes': size, 'source': m['source'],
                'created': m['created'], 'schema_version': m['schema_version'],
                'index': self.index_kind}

    def close(self) -> None:
        self._arrays = {}
        self._index = None

    def __enter__(self) -> MapDatabase:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read_manifest(path: Path) -> dict[str, Any]:
    """Load and check ``path/manifest.json`` (format, schema version, own checksum)."""
    if not path.is_dir():
        raise MapDatabaseError(f'{path}: no map database here (build one with '
                               '`hotfloc build-map SOURCE -o MAP`)')
    mpath = path / MANIFEST
    try:
        manifest = json.loads(mpath.read_text())
    except FileNotFoundError as exc:
        raise MapDatabaseError(f'{path}: manifest.json is missing; not a complete map '
                               'database (rebuild it with `hotfloc build-map`)') from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MapDatabaseError(f'{mpath}: unreadable manifest: {exc}') from exc
    if not isinstance(manifest, dict) or manifest.get('format') != FORMAT_NAME:
        raise MapDatabaseError(f'{mpath}: not a hotfloc map manifest')
    if manifest.get('schema_version') != SCHEMA_VERSION:
        raise MapDatabaseError(f'{mpath}: schema version {manifest.get("schema_version")}, '
                               f'this hotfloc reads {SCHEMA_VERSION}; rebuild the map')
    if manifest.get('manifest_sha256') != manifest_digest(manifest):
        raise MapDatabaseError(f'{mpath}: manifest checksum mismatch (edited or corrupt); '
                               'rebuild the map')
    return manifest


def _open_arrays(path: Path, manifest: dict[str, Any]) -> dict[str, np.ndarray]:
    try:
        m = int(manifest['entries'])
        specs = all_array_specs(manifest['descriptor_dim'], manifest['level_dims'],
                                manifest.get('polar_map_shape'))
        metas = manifest['arrays']
        level_points = [int(k) for k in manifest['level_points']]
    except (KeyError, TypeError, ValueError) as exc:
        raise MapDatabaseError(f'{path}: manifest lacks or mangles {exc}') from exc
    if set(metas) != set(specs):
        raise MapDatabaseError(f'{path}: manifest lists arrays {sorted(metas)}, expected '
                               f'{sorted(specs)}')
    arrays = {}
    for name, (dtype, row) in specs.items():
        rows = m + 1 if name.endswith('_offsets') else m
        if name.startswith('level') and not name.endswith('_offsets'):
            rows = level_points[int(name[5:].split('_')[0])]
        expected = (rows, *row)
        arrays[name] = _open_array(path / metas[name]['file'], np.dtype(dtype), expected)
    for s, k in enumerate(level_points):
        off = arrays[f'level{s}_offsets']
        if int(off[0]) != 0 or int(off[-1]) != k or (np.diff(off) < 0).any():
            raise MapDatabaseError(f'{path}: level{s}_offsets is inconsistent (corrupt map)')
    return arrays


def _open_array(file: Path, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.load(file, mmap_mode='r', allow_pickle=False)
    except FileNotFoundError as exc:
        raise MapDatabaseError(f'{file}: array file missing (incomplete map)') from exc
    except (OSError, ValueError, EOFError) as exc:
        raise MapDatabaseError(f'{file}: unreadable or truncated array ({exc})') from exc
    if arr.dtype != dtype or arr.shape != shape:
        raise MapDatabaseError(f'{file}: {arr.dtype} {arr.shape}, manifest says {dtype} {shape}')
    expected_size = int(arr.offset) + arr.nbytes
    if file.stat().st_size != expected_size:
        raise MapDatabaseError(f'{file}: {file.stat().st_size} bytes, expected {expected_size} '
                               '(truncated or padded)')
    return arr
