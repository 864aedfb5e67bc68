"""MapDatabase: open a map directory (memory-mapped), check it, and search it with faiss.

Format: docs/database.md and ``database_format.py``. Build one with
``database_writer.MapDatabaseWriter``. Opening checks the manifest (schema, its own checksum,
model fingerprint) and every array's header, dtype, shape and length; ``verify=True`` /
``verify()`` also checks the sha256 of every array's data, and ``check()`` names the damaged
entries (per-entry checksums, ``entry_sums.npy``). ``skip_damaged=True`` opens a damaged map
without its damaged entries: search never returns them.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hotfloc_core.database_format import (
    ENTRY_SUM_ALGORITHM,
    ENTRY_SUMS,
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    all_array_specs,
    data_sha256,
    entry_row_ranges,
    entry_sums_of,
    level_of,
    manifest_digest,
)
from hotfloc_core.errors import InputError, MapDatabaseError
from hotfloc_core.types import LevelFeatures

__all__ = ['MapDamage', 'MapDatabase', 'is_aerial_map']
log = logging.getLogger(__name__)
# faiss logs every SIMD variant it fails to load at INFO, which reads like an error.
logging.getLogger('faiss.loader').setLevel(logging.WARNING)


# An entry whose rotation is this close to the identity is axis-aligned with the map (radians).
AXIS_ALIGNED_RAD = 1e-3


def is_aerial_map(db) -> bool:
    """True when ``db`` (anything with ``poses`` (M, 4, 4)) holds at least two entries and every
    entry's frame is axis-aligned with the map: aerial (ALS) tiles, whose T_map_tile are pure
    translations (docs/database.md). A ground robot's session never turns so little. The
    answer is kept on the object (entries never change after a map is opened)."""
    cached = getattr(db, '_is_aerial', None)
    if cached is not None:
        return cached
    try:
        poses = getattr(db, 'poses', None)
    except (KeyError, OSError, ValueError):     # a damaged map without readable poses
        poses = None
    answer = False
    if poses is not None and len(poses) >= 2:
        rot = np.asarray(poses, dtype=np.float64)[:, :3, :3]
        answer = bool(np.abs(rot - np.eye(3)).max() < AXIS_ALIGNED_RAD)
    try:
        db._is_aerial = answer
    except AttributeError:
        pass
    return answer


def _entry_list(entries: tuple[int, ...], limit: int = 8) -> str:
    head = ', '.join(str(i) for i in entries[:limit])
    more = f' (+{len(entries) - limit} more)' if len(entries) > limit else ''
    return f'entr{"y" if len(entries) == 1 else "ies"} {head}{more}'


@dataclass(frozen=True)
class MapDamage:
    """What a checksum check found: per damaged file the damaged entries (sorted), or None
    where the damage cannot be located to entries (``reason`` says why)."""

    files: dict[str, tuple[int, ...] | None] = field(default_factory=dict)
    reason: str = ''

    @property
    def ok(self) -> bool:
        return not self.files

    @property
    def located(self) -> bool:
        """True when every damaged byte is attributed to entries (so they can be skipped)."""
        return all(v is not None for v in self.files.values())

    @property
    def entries(self) -> frozenset[int]:
        """Union of the damaged entries of every file."""
        return frozenset(i for v in self.files.values() if v for i in v)

    def describe(self) -> str:
        """One line: 'checksum mismatch in FILE (entries ...), FILE2 (...)'."""
        parts = [f'{f} ({_entry_list(v)})' if v else f for f, v in self.files.items()]
        text = 'checksum mismatch in ' + ', '.join(parts)
        return f'{text} ({self.reason})' if self.reason else text


class MapDatabase:
    """A read-only, memory-mapped map: global descriptors, poses, stamps, per-level features.

    ``dropped``: entries left out of the search (damaged entries with ``skip_damaged``); their
    indices stay valid for ``pose``/``stamp`` but ``levels``/``polar_maps`` refuse them.
    """

    def __init__(self, path: Path, manifest: dict[str, Any], arrays: dict[str, np.ndarray],
                 index: str = 'flat', ivf_threshold: int = 100_000, nprobe: int = 16,
                 dropped: frozenset[int] = frozenset(), damage: MapDamage | None = None
                 ) -> None:
        self.path = path
        self.manifest = manifest
        self._arrays = arrays
        self.dropped_entries = frozenset(int(i) for i in dropped)
        self.damage = damage        # result of the check at open (None: not checked)
        m = int(manifest['entries'])
        self._ids: np.ndarray | None = None      # searchable entry of each index row
        if self.dropped_entries:
            keep = np.ones(m, dtype=bool)
            keep[sorted(self.dropped_entries)] = False
            self._ids = np.flatnonzero(keep).astype(np.int64)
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
             nprobe: int = 16, skip_damaged: bool = False) -> MapDatabase:
        """Open and check a map; MapDatabaseError names what is wrong and what to do.

        verify: check every checksum first (a damaged map is refused, naming file + entries).
        skip_damaged: check (even without ``verify``) and, where the damage is located to
        entries, open without those entries (a warning says how many); damage that cannot be
        located (header, length, manifest, a map without per-entry checksums) is still refused.
        """
        p = Path(path)
        manifest, arrays, structural = _load(p, expected_fingerprint, tolerate=skip_damaged)
        damage, dropped = None, frozenset()
        if verify or skip_damaged:
            damage = check_map(p, manifest, arrays, structural)
            if not damage.ok:
                if not skip_damaged:
                    raise damage_error(p, damage)
                if not damage.located:
                    raise MapDatabaseError(f'{p}: {damage.describe()}; cannot skip damage '
                                           'that is not located to entries, rebuild the map '
                                           'with `hotfloc build-map`')
                dropped = damage.entries
                if len(dropped) >= int(manifest['entries']):
                    raise MapDatabaseError(f'{p}: {damage.describe()}; every entry is damaged, '
                                           'rebuild the map with `hotfloc build-map`')
                log.warning('%s: %d of %d entries dropped as damaged (%s); rebuild the map to '
                            'get them back', p, len(dropped), manifest['entries'],
                            damage.describe())
        return cls(p, manifest, arrays, index, ivf_threshold, nprobe, dropped, damage)

    @classmethod
    def inspect(cls, path: str | Path, expected_fingerprint: str | None = None) -> MapDatabase:
        """Open for a report (``hotfloc info --verify``): check every checksum, tolerating
        damaged entries; ``db.damage`` says what is damaged, nothing is dropped. Damage that
        prevents opening at all (manifest, headers, lengths) is still a MapDatabaseError."""
        p = Path(path)
        manifest, arrays, structural = _load(p, expected_fingerprint, tolerate=True)
        return cls(p, manifest, arrays, damage=check_map(p, manifest, arrays, structural))

    @classmethod
    def from_config(cls, path: str | Path, retrieval_cfg, expected_fingerprint: str | None = None,
                    verify: bool = False, skip_damaged: bool = False) -> MapDatabase:
        """Open with the index options of a ``RetrievalConfig`` section."""
        return cls.open(path, expected_fingerprint, verify, index=retrieval_cfg.index,
                        ivf_threshold=retrieval_cfg.ivf_threshold,
                        nprobe=retrieval_cfg.ivf_nprobe, skip_damaged=skip_damaged)

    def check(self) -> MapDamage:
        """Check every checksum (reads every byte) and name the damaged entries per file."""
        return check_map(self.path, self.manifest, self._arrays, {})

    def verify(self) -> None:
        """Check the sha256 of every array (reads every byte); MapDatabaseError naming the
        damaged files and entries on a mismatch."""
        damage = self.check()
        if not damage.ok:
            raise damage_error(self.path, damage)

    def _build_index(self, kind: str, ivf_threshold: int, nprobe: int) -> Any:
        import faiss

        desc = self._arrays['global_desc']
        if self._ids is not None:
            desc = desc[self._ids]
        desc = np.ascontiguousarray(desc, dtype=np.float32)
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

    @property
    def searchable(self) -> int:
        """Entries search can return (all but the dropped ones)."""
        return len(self) - len(self.dropped_entries)

    def _check_index(self, i: int, usable: bool = False) -> int:
        i = int(i)
        if not 0 <= i < len(self):
            raise IndexError(f'entry {i} outside map of {len(self)} entries')
        if usable and i in self.dropped_entries:
            raise MapDatabaseError(f'{self.path}: entry {i} was dropped as damaged')
        return i

    def pose(self, i: int) -> np.ndarray:
        """T_map_body (4, 4) float64 of entry ``i`` (a copy)."""
        return np.array(self.poses[self._check_index(i)], dtype=np.float64)

    def stamp(self, i: int) -> int:
        return int(self.stamps[self._check_index(i)])

    def levels(self, i: int, device: str | torch.device = 'cpu') -> list[LevelFeatures]:
        """Local features of entry ``i``, fine -> coarse, float32 tensors, batch 0."""
        i = self._check_index(i, usable=True)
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
        idx = [self._check_index(i, usable=True)
               for i in np.asarray(indices, dtype=np.int64).reshape(-1)]
        return np.asarray(self._arrays['polar_map'][idx], dtype=np.float32)

    def search(self, desc: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-k entries by inner product with (D,) or (Q, D) descriptors.

        Returns (indices int64, scores float32) of shape (k,) or (Q, k), best first; k is
        clipped to the number of searchable entries (dropped entries are never returned).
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
        k = max(1, min(int(k), self.searchable))
        scores, idx = self._index.search(q, k)
        idx, scores = idx.astype(np.int64), scores.astype(np.float32)
        if self._ids is not None:   # index rows -> entry indices (-1: faiss found too few)
            idx = np.where(idx >= 0, self._ids[np.clip(idx, 0, None)], -1)
        return (idx[0], scores[0]) if single else (idx, scores)

    def summary(self) -> dict[str, Any]:
        """Entries, model fingerprint, sizes and source (for `hotfloc info`)."""
        m = self.manifest
        files = [a['file'] for a in m['arrays'].values()]
        if 'entry_sums' in m:
            files.append(m['entry_sums']['file'])
        size = sum((self.path / f).stat().st_size for f in files)
        return {'path': str(self.path), 'entries': len(self), 'fingerprint': self.fingerprint,
                'descriptor_dim': self.descriptor_dim, 'level_dims': self.level_dims,
                'level_points': m['level_points'], 'size_bytes': size, 'source': m['source'],
                'created': m['created'], 'schema_version': m['schema_version'],
                'index': self.index_kind, 'entry_checksums': 'entry_sums' in m,
                'dropped_entries': sorted(self.dropped_entries),
                'aerial_tiles': is_aerial_map(self)}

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


def _load(path: Path, expected_fingerprint: str | None, tolerate: bool
          ) -> tuple[dict[str, Any], dict[str, np.ndarray], dict[str, set[int]]]:
    manifest = read_manifest(path)
    fp = manifest['fingerprint']
    if expected_fingerprint is not None and fp != expected_fingerprint:
        raise MapDatabaseError(f'{path}: built with model {fp[:16]}, but the loaded model is '
                               f'{expected_fingerprint[:16]}; rebuild the map with '
                               '`hotfloc build-map` and these weights')
    return (manifest, *_open_arrays(path, manifest, tolerate=tolerate))


def damage_error(path: Path, damage: MapDamage) -> MapDatabaseError:
    hint = (' (or use it without the damaged entries: --skip-damaged, node '
            'skip_damaged_entries:=true)' if damage.located else '')
    return MapDatabaseError(f'{path}: {damage.describe()}; the map is corrupt, rebuild it with '
                            f'`hotfloc build-map`{hint}')


def _entry_sums_meta(path: Path, manifest: dict[str, Any], names: list[str]
                     ) -> dict[str, Any] | None:
    meta = manifest.get('entry_sums')
    if meta is None:
        return None
    try:
        ok = (meta['algorithm'] == ENTRY_SUM_ALGORITHM and sorted(meta['columns']) == sorted(names)
              and meta['file'] == ENTRY_SUMS)
    except (KeyError, TypeError) as exc:
        raise MapDatabaseError(f'{path / MANIFEST}: entry_sums lacks {exc}') from exc
    if not ok:
        raise MapDatabaseError(f'{path / MANIFEST}: entry_sums ({meta.get("algorithm")}, '
                               f'{meta.get("file")}) does not describe this map\'s arrays')
    return meta


def _open_arrays(path: Path, manifest: dict[str, Any], tolerate: bool = False
                 ) -> tuple[dict[str, np.ndarray], dict[str, set[int]]]:
    """Open every array (header, dtype, shape, length against the manifest) and check the
    offsets' structure. Returns the arrays (``ENTRY_SUMS`` included when the map has per-entry
    checksums) and, with ``tolerate``, the entries whose offsets are inconsistent per file
    (without it those are a MapDatabaseError naming file and entry)."""
    try:
        m = int(manifest['entries'])
        specs = all_array_specs(manifest['descriptor_dim'], manifest['level_dims'],
                                manifest.get('polar_map_shape'))
        metas = manifest['arrays']
        level_points = [int(k) for k in manifest['level_points']]
        if len(level_points) != len(manifest['level_dims']):
            raise ValueError('level_points')
    except (KeyError, TypeError, ValueError) as exc:
        raise MapDatabaseError(f'{path}: manifest lacks or mangles {exc}') from exc
    if set(metas) != set(specs):
        raise MapDatabaseError(f'{path}: manifest lists arrays {sorted(metas)}, expected '
                               f'{sorted(specs)}')
    arrays: dict[str, np.ndarray] = {}
    # Offsets first, so a truncated level array can name the entry where it breaks.
    for name in sorted(specs, key=lambda n: not n.endswith('_offsets')):
        dtype, row = specs[name]
        s = level_of(name)
        rows = m + 1 if name.endswith('_offsets') else m
        if s is not None and not name.endswith('_offsets'):
            rows = level_points[s]
        expected = (rows, *row)
        meta = metas[name]
        if not isinstance(meta, dict) or 'file' not in meta:
            raise MapDatabaseError(f'{path / MANIFEST}: array {name} has no file')
        if list(meta.get('shape', [])) != list(expected) or meta.get('dtype') != dtype:
            raise MapDatabaseError(f'{path / MANIFEST}: {meta["file"]} listed as '
                                   f'{meta.get("dtype")} {meta.get("shape")}, but the map\'s '
                                   f'entries / level_points make it {dtype} {list(expected)} '
                                   '(corrupt manifest)')
        owner = _row_owner(name, arrays.get(f'level{s}_offsets') if s is not None else None)
        arrays[name] = _open_array(path / meta['file'], np.dtype(dtype), expected, owner)
    sums_meta = _entry_sums_meta(path, manifest, list(specs))
    if sums_meta is not None:
        arrays[ENTRY_SUMS] = _open_array(path / ENTRY_SUMS, np.dtype('<u8'),
                                         (m, len(sums_meta['columns'])), lambda r: r)
    structural: dict[str, set[int]] = {}
    for s, k in enumerate(level_points):
        off = np.asarray(arrays[f'level{s}_offsets'], dtype=np.int64)
        ok = (off[:-1] >= 0) & (off[:-1] <= off[1:]) & (off[1:] <= k)
        if int(off[0]) != 0:
            ok[0] = False
        if int(off[-1]) != k:
            ok[-1] = False
        bad = set(np.flatnonzero(~ok).tolist())
        if bad and not tolerate:
            raise MapDatabaseError(f'{path}: level{s}_offsets.npy is inconsistent at '
                                   f'{_entry_list(tuple(sorted(bad)))} (corrupt map; '
                                   'rebuild it with `hotfloc build-map`)')
        if bad:
            structural[metas[f'level{s}_offsets']['file']] = bad
    return arrays, structural


def _row_owner(name: str, offsets: np.ndarray | None):
    """row index -> the entry that owns it (for naming the entry where a file is cut)."""
    if name.endswith('_offsets'):
        return lambda r: max(r - 1, 0)
    if level_of(name) is None:
        return lambda r: r
    if offsets is None:
        return None
    return lambda r: max(int(np.searchsorted(offsets, r, side='right')) - 1, 0)


def _open_array(file: Path, dtype: np.dtype, shape: tuple[int, ...], owner=None) -> np.ndarray:
    from numpy.lib import format as npy_format

    try:
        with open(file, 'rb') as fh:
            version = npy_format.read_magic(fh)
            read = (npy_format.read_array_header_1_0 if version == (1, 0)
                    else npy_format.read_array_header_2_0)
            hshape, fortran, hdtype = read(fh)
            header_len = fh.tell()
    except FileNotFoundError as exc:
        raise MapDatabaseError(f'{file}: array file missing (incomplete map)') from exc
    except (OSError, ValueError, EOFError) as exc:
        raise MapDatabaseError(f'{file}: unreadable npy header ({exc})') from exc
    if hdtype != dtype or tuple(hshape) != shape or fortran:
        raise MapDatabaseError(f'{file}: {hdtype} {tuple(hshape)}, manifest says {dtype} '
                               f'{shape}')
    row_bytes = dtype.itemsize * int(np.prod(shape[1:], dtype=np.int64))
    expected_size = header_len + row_bytes * shape[0]
    size = file.stat().st_size
    if size != expected_size:
        where = ''
        if size < expected_size and owner is not None and row_bytes:
            where = f'; cut at entry {owner(max(size - header_len, 0) // row_bytes)}'
        raise MapDatabaseError(f'{file}: {size} bytes, expected {expected_size} '
                               f'({"truncated" if size < expected_size else "padded"}{where})')
    try:
        return np.load(file, mmap_mode='r', allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise MapDatabaseError(f'{file}: unreadable array ({exc})') from exc


def check_map(path: Path, manifest: dict[str, Any], arrays: dict[str, np.ndarray],
              structural: dict[str, set[int]]) -> MapDamage:
    """Whole-file sha256 of every array; where one differs, the per-entry checksums name the
    damaged entries (offsets first: an entry whose bounds are damaged is not re-hashed in its
    level arrays, its damage is already known). ``structural``: file -> entries whose offsets
    failed the open checks (merged in)."""
    metas = manifest['arrays']
    m = int(manifest['entries'])
    mismatched = [name for name, meta in metas.items()
                  if data_sha256(path / meta['file'], int(arrays[name].offset)) != meta['sha256']]
    sums_meta = manifest.get('entry_sums')
    files: dict[str, tuple[int, ...] | None] = {}
    reason = ''
    sums = None
    if sums_meta is None:
        if mismatched:
            reason = ('this map has no per-entry checksums (built by an older hotfloc), so '
                      'entries cannot be named')
    elif data_sha256(path / ENTRY_SUMS, int(arrays[ENTRY_SUMS].offset)) != sums_meta['sha256']:
        files[ENTRY_SUMS] = None
        reason = 'the per-entry checksums are damaged, so entries cannot be named'
    else:
        sums = np.asarray(arrays[ENTRY_SUMS])
    bad_bounds: dict[int, set[int]] = {}
    for name in sorted(mismatched, key=lambda n: not n.endswith('_offsets')):
        file = metas[name]['file']
        if sums is None:
            files[file] = None
            continue
        s = level_of(name)
        arr = arrays[name]
        offsets = None if s is None else arrays[f'level{s}_offsets']
        skip = bad_bounds.get(s, set()) if not name.endswith('_offsets') else set()
        ranges = entry_row_ranges(name, m, offsets)
        got = entry_sums_of(arr, ranges, skip)
        want = sums[:, sums_meta['columns'].index(name)]
        valid = (ranges[:, 0] >= 0) & (ranges[:, 0] <= ranges[:, 1]) & \
            (ranges[:, 1] <= arr.shape[0])
        bad = set(np.flatnonzero((got != want) | ~valid).tolist()) - skip
        if name.endswith('_offsets'):
            bad_bounds[s] = bad
        elif not bad and skip:
            # Every entry with intact bounds matched: the damage lies in rows owned by the
            # entries whose bounds are damaged.
            bad = skip
        files[file] = tuple(sorted(bad)) if bad else None
        if not bad:
            reason = f'{file} differs outside any entry'
    for file, bad in structural.items():
        known = files.get(file) or ()
        files[file] = tuple(sorted(set(known) | bad)) if (file not in files or known) else None
    return MapDamage(files, reason)
