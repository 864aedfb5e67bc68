"""MapDatabaseWriter: streams entries into a temporary directory and swaps it into place.

Memory use is independent of map size (each ``add`` writes straight to the array files). The
temporary directory lives next to the target (same filesystem) as ``.NAME.partial-PID-RAND``;
``commit`` fsyncs everything and renames (or atomically exchanges, with --overwrite/--append)
it into place, so a crash at any point leaves either the old map or the new one, never a
partial map. Stale partial directories of dead processes are removed on the next build.
Every entry's per-array checksums are streamed into ``entry_sums.npy`` alongside (see
``database_format``), so a later check can name a damaged entry.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import secrets
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from hotfloc_core.database_format import (
    ENTRY_SUM_ALGORITHM,
    ENTRY_SUMS,
    FORMAT_NAME,
    MANIFEST,
    SCHEMA_VERSION,
    ArrayStream,
    all_array_specs,
    entry_digest,
    entry_row_ranges,
    entry_sums_of,
    exchange_paths,
    fsync_dir,
    level_of,
    manifest_digest,
)
from hotfloc_core.errors import MapDatabaseError

log = logging.getLogger(__name__)
COPY_ROWS = 1 << 16


def _np(x: Any) -> np.ndarray:
    if hasattr(x, 'detach'):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_partials(target: Path) -> None:
    """Delete ``.NAME.partial-PID-*`` siblings of ``target`` whose process is gone."""
    for p in target.parent.glob(f'.{target.name}.partial-*'):
        try:
            pid = int(p.name.rsplit('.partial-', 1)[1].split('-')[0])
        except (IndexError, ValueError):
            continue
        if not _pid_alive(pid):
            log.info('removing stale partial map %s', p)
            shutil.rmtree(p, ignore_errors=True)


class MapDatabaseWriter:
    """Build (or extend) a map database at ``path``; call ``add`` per cloud, then ``commit``.

    level_dims: local feature dim per pyramid level, fine -> coarse (from the network).
    source: human-readable description of the session the entries come from.
    overwrite: replace an existing map (only once the new one is complete).
    append: start from the entries of the existing map (same fingerprint and dims required).
    Used as a context manager it commits on a clean exit and aborts on an exception.
    """

    def __init__(self, path: str | Path, fingerprint: str, level_dims: list[int], source: str,
                 overwrite: bool = False, append: bool = False) -> None:
        self.path = Path(path).absolute()
        self.fingerprint = str(fingerprint)
        self.level_dims = [int(d) for d in level_dims]
        self.sources = [str(source)]
        self.descriptor_dim: int | None = None
        self.polar_map_shape: tuple[int, ...] | None = None
        self._streams: dict[str, ArrayStream] = {}
        self._sums: ArrayStream | None = None      # entry_sums.npy, one row per entry
        self._sum_columns: list[str] = []
        self._level_counts = [0] * len(self.level_dims)
        self._done = False
        self._check_target(overwrite, append)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_partials(self.path)
        self.tmp = self.path.parent / (f'.{self.path.name}.partial-{os.getpid()}-'
                                       f'{secrets.token_hex(4)}')
        self.tmp.mkdir()
        self.entries = 0
        try:
            if append:
                self._copy_existing()
        except BaseException:
            self.abort()
            raise

    def _check_target(self, overwrite: bool, append: bool) -> None:
        if overwrite and append:
            raise MapDatabaseError('--overwrite and --append exclude each other')
        if not self.level_dims:
            raise MapDatabaseError('level_dims is empty: the network reported no levels')
        exists = self.path.exists()
        if append and not exists:
            raise MapDatabaseError(f'{self.path}: --append needs an existing map')
        if exists and not (overwrite or append):
            raise MapDatabaseError(f'{self.path} already exists; pass --overwrite to replace '
                                   'it or --append to add this session to it')
        if exists and overwrite:
            is_map = (self.path / MANIFEST).is_file()
            if not (is_map or (self.path.is_dir() and not any(self.path.iterdir()))):
                raise MapDatabaseError(f'{self.path} exists and is not a map database; '
                                       'refusing to overwrite it')

    def _stream(self, name: str) -> ArrayStream:
        if name not in self._streams:
            assert self.descriptor_dim is not None
            dtype, row = self._specs()[name]
            self._streams[name] = ArrayStream(self.tmp / f'{name}.npy', dtype, row)
            if name.endswith('_offsets'):
                self._streams[name].write(np.zeros(1, dtype=np.int64))
        return self._streams[name]

    def _specs(self) -> dict:
        return all_array_specs(self.descriptor_dim, self.level_dims, self.polar_map_shape)

    def _open_streams(self) -> None:
        assert self.descriptor_dim is not None
        for name in self._specs():
            self._stream(name)
        self._sum_columns = list(self._specs())
        self._sums = ArrayStream(self.tmp / ENTRY_SUMS, '<u8', (len(self._sum_columns),))

    def _copy_existing(self) -> None:
        from hotfloc_core.database import MapDatabase

        with MapDatabase.open(self.path, expected_fingerprint=self.fingerprint,
                              verify=True) as old:     # never extend a corrupt map
            if old.level_dims != self.level_dims:
                raise MapDatabaseError(f'{self.path}: level dims {old.level_dims} differ from '
                                       f'the network ({self.level_dims}); cannot append')
            self.descriptor_dim = old.descriptor_dim
            self.polar_map_shape = old.polar_map_shape
            self.sources = list(old.manifest.get('source', [])) + self.sources
            self._open_streams()
            for name, stream in self._streams.items():
                arr = old.array(name)
                start = 1 if name.endswith('_offsets') else 0
                for i in range(start, arr.shape[0], COPY_ROWS):
                    stream.write(arr[i:i + COPY_ROWS])
            # Recomputed from the verified arrays (old maps may have no per-entry sums).
            cols = []
            for name in self._sum_columns:
                s = level_of(name)
                off = None if s is None else old.array(f'level{s}_offsets')
                cols.append(entry_sums_of(old.array(name),
                                          entry_row_ranges(name, len(old), off)))
            self._sums.write(np.stack(cols, axis=1))
            self.entries = len(old)
            self._level_counts = [int(old.array(f'level{s}_offsets')[-1])
                                  for s in range(len(self.level_dims))]

    def add(self, levels: list, global_desc: Any, T_map_body: np.ndarray, stamp_ns: int,
            polar_map: Any = None) -> int:
        """Append one cloud; returns its entry index.

        levels: LevelFeatures of this cloud alone, fine -> coarse (parents local to the cloud).
        global_desc: (D,) float32 unit-norm descriptor. T_map_body: (4, 4) float64.
        polar_map: (C, R, S) polar feature map (networks with the polar branch), else None;
        every entry of a map has one or none.
        """
        if self._done:
            raise MapDatabaseError('writer already committed or aborted')
        desc = _np(global_desc).astype(np.float32).reshape(-1)
        T = np.asarray(T_map_body, dtype=np.float64)
        arrays = self._validate(levels, desc, T)
        pmap = None if polar_map is None else _np(polar_map).astype(np.float32)
        if self.descriptor_dim is None:
            self.descriptor_dim = int(desc.shape[0])
            self.polar_map_shape = None if pmap is None else tuple(pmap.shape)
            self._open_streams()
        if (pmap is None) != (self.polar_map_shape is None) or (
                pmap is not None and (tuple(pmap.shape) != self.polar_map_shape
                                      or not np.isfinite(pmap).all())):
            raise MapDatabaseError(f'polar map {None if pmap is None else pmap.shape} does not '
                                   f'match the map ({self.polar_map_shape}) or is not finite')
        sums: dict[str, int] = {}

        def put(name: str, rows: np.ndarray) -> None:
            sums[name] = entry_digest(self._stream(name).write(rows))

        try:
            if pmap is not None:
                put('polar_map', pmap.astype(np.float16)[None])
            put('global_desc', desc[None])
            put('poses', T[None])
            put('stamps', np.array([int(stamp_ns)], dtype=np.int64))
            for s, (xyz, feats, parent) in enumerate(arrays):
                put(f'level{s}_feats', feats)
                put(f'level{s}_xyz', xyz)
                put(f'level{s}_parent', parent)
                bounds = np.array([self._level_counts[s], self._level_counts[s] + len(xyz)],
                                  dtype='<i8')
                self._stream(f'level{s}_offsets').write(bounds[1:])
                sums[f'level{s}_offsets'] = entry_digest(bounds.tobytes())
                self._level_counts[s] += xyz.shape[0]
            self._sums.write(np.array([[sums[n] for n in self._sum_columns]], dtype=np.uint64))
        except OSError as exc:
            self.abort()
            raise MapDatabaseError(f'writing {self.tmp} failed: {exc}; nothing was changed at '
                                   f'{self.path}') from exc
        self.entries += 1
        return self.entries - 1

    def _validate(self, levels: list, desc: np.ndarray, T: np.ndarray) -> list:
        if self.descriptor_dim is not None and desc.shape[0] != self.descriptor_dim:
            raise MapDatabaseError(f'global descriptor has dim {desc.shape[0]}, map has '
                                   f'{self.descriptor_dim}')
        if not np.isfinite(desc).all() or T.shape != (4, 4) or not np.isfinite(T).all():
            raise MapDatabaseError('entry has a non-finite descriptor or a bad (4, 4) pose')
        if len(levels) != len(self.level_dims):
            raise MapDatabaseError(f'{len(levels)} levels given, map has {len(self.level_dims)}')
        out = []
        sizes = [len(lv) for lv in levels] + [0]
        for s, lv in enumerate(levels):
            xyz = _np(lv.xyz).astype(np.float32)
            feats = _np(lv.feats).astype(np.float32)
            parent = _np(lv.parent).astype(np.int64).reshape(-1)
            if feats.shape != (xyz.shape[0], self.level_dims[s]) or xyz.shape[1:] != (3,) \
                    or parent.shape[0] != xyz.shape[0]:
                raise MapDatabaseError(f'level {s}: xyz {xyz.shape}, feats {feats.shape}, '
                                       f'parent {parent.shape} do not match dim '
                                       f'{self.level_dims[s]}')
            hi = 0 if s == len(levels) - 1 else sizes[s + 1]
            if parent.size and (parent.min() < -1 or parent.max() >= hi):
                raise MapDatabaseError(f'level {s}: parent index outside [-1, {hi})')
            if not (np.isfinite(xyz).all() and np.isfinite(feats).all()):
                raise MapDatabaseError(f'level {s}: non-finite centroids or features')
            out.append((xyz, feats.astype(np.float16), parent))
        return out

    def commit(self) -> Path:
        """Finish the arrays, write the manifest, fsync, and move the map into place."""
        if self._done:
            raise MapDatabaseError('writer already committed or aborted')
        if self.entries == 0:
            self.abort()
            raise MapDatabaseError(f'no entries were added; {self.path} was not written')
        try:
            manifest = self._finish_arrays()
            text = json.dumps(manifest, indent=2, sort_keys=True)
            with open(self.tmp / MANIFEST, 'w') as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
            fsync_dir(self.tmp)
            self._swap_into_place()
        except OSError as exc:
            self.abort()
            raise MapDatabaseError(f'committing {self.path} failed: {exc}; the previous map '
                                   '(if any) is unchanged') from exc
        self._done = True
        log.info('map database %s: %d entries committed', self.path, self.entries)
        return self.path

    def _finish_arrays(self) -> dict[str, Any]:
        from hotfloc_core import __version__

        arrays = {name: s.finish() for name, s in self._streams.items()}
        entry_sums = {**self._sums.finish(), 'algorithm': ENTRY_SUM_ALGORITHM,
                      'columns': self._sum_columns}
        manifest = {
            'format': FORMAT_NAME, 'schema_version': SCHEMA_VERSION,
            'created': _dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds'),
            'hotfloc_version': __version__, 'source': self.sources,
            'fingerprint': self.fingerprint, 'entries': self.entries,
            'descriptor_dim': self.descriptor_dim, 'level_dims': self.level_dims,
            'level_points': self._level_counts, 'arrays': arrays,
            'entry_sums': entry_sums,
        }
        if self.polar_map_shape is not None:
            manifest['polar_map_shape'] = list(self.polar_map_shape)
        manifest['manifest_sha256'] = manifest_digest(manifest)
        return manifest

    def _swap_into_place(self) -> None:
        if not self.path.exists():
            os.rename(self.tmp, self.path)
        elif exchange_paths(self.tmp, self.path):
            shutil.rmtree(self.tmp, ignore_errors=True)
        else:
            old = self.path.parent / f'.{self.path.name}.old-{os.getpid()}'
            os.rename(self.path, old)
            os.rename(self.tmp, self.path)
            shutil.rmtree(old, ignore_errors=True)
        fsync_dir(self.path.parent)

    def abort(self) -> None:
        """Drop everything written so far; the target is left as it was."""
        for s in self._streams.values():
            s.close()
        if self._sums is not None:
            self._sums.close()
        self._done = True
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> MapDatabaseWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._done:
            return
        if exc_type is None:
            self.commit()
        else:
            self.abort()
