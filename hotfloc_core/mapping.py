"""build_map: prior session (bag or folder) -> keyframes -> batched encoding -> map database.

Memory is bounded by one encoding batch: clouds stream from the source, each batch is encoded
and written straight to the database writer, which streams to disk.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hotfloc_core.database_writer import MapDatabaseWriter
from hotfloc_core.errors import InputError, MapDatabaseError
from hotfloc_core.io import open_source
from hotfloc_core.types import Encoding

log = logging.getLogger(__name__)


class KeyframeSelector:
    """Keep a submap when it is at least ``spacing_m`` (translation) from the last kept one."""

    def __init__(self, spacing_m: float) -> None:
        self.spacing_m = float(spacing_m)
        self._last: np.ndarray | None = None

    def accept(self, T_map_body: np.ndarray) -> bool:
        t = np.asarray(T_map_body)[:3, 3]
        if self._last is not None and np.linalg.norm(t - self._last) < self.spacing_m:
            return False
        self._last = t.copy()
        return True


def build_map(source_path: str | Path, out_path: str | Path,
              encoder: Callable[[list[torch.Tensor]], Encoding], fingerprint: str,
              level_dims: list[int], preprocessor: Callable[[np.ndarray], np.ndarray], cfg: Any,
              cloud_topic: str | None = None, pose_topic: str | None = None,
              overwrite: bool = False, append: bool = False, progress: bool = True
              ) -> dict[str, Any]:
    """Build (or extend) the map database ``out_path`` from a bag or folder dataset.

    encoder: list of (N_i, 3) float32 body-frame clouds -> Encoding (e.g. ``network.encode``).
    cfg: HotflocConfig (its ``build`` section is used) or a BuildConfig.
    Returns a summary dict (entries written, clouds read/skipped and why, seconds).
    """
    from tqdm import tqdm

    build = getattr(cfg, 'build', cfg)
    t0 = time.perf_counter()
    # 1. Open the source first: topic discovery errors come before any file is touched.
    source = open_source(source_path, cloud_topic, pose_topic, build.max_pose_gap_s)
    selector = KeyframeSelector(build.keyframe_spacing_m)
    stats = {'clouds_read': 0, 'skipped_spacing': 0, 'skipped_preprocess': 0}
    writer = MapDatabaseWriter(out_path, fingerprint, level_dims,
                               str(Path(source_path).resolve()), overwrite, append)
    first_entry = writer.entries
    with writer:
        batch: list[tuple[np.ndarray, np.ndarray, int]] = []
        bar = tqdm(source, total=len(source), disable=not progress, unit='cloud',
                   desc='build-map')
        for submap, T_map_body in bar:
            stats['clouds_read'] += 1
            # 2. Keyframe spacing, then preprocessing (a bad cloud is skipped, not fatal).
            if not selector.accept(T_map_body):
                stats['skipped_spacing'] += 1
                continue
            try:
                points = preprocessor(submap.points)
            except InputError as exc:
                stats['skipped_preprocess'] += 1
                log.warning('cloud at %d ns skipped: %s', submap.stamp_ns, exc)
                continue
            batch.append((points, T_map_body, submap.stamp_ns))
            # 3. Batched encoding, written straight to the database.
            if len(batch) >= build.batch_size:
                _encode_and_add(writer, encoder, batch)
                batch = []
        if batch:
            _encode_and_add(writer, encoder, batch)
        bar.close()
        if writer.entries == first_entry:
            writer.abort()
            raise MapDatabaseError(f'{source_path}: no usable clouds ({stats}); '
                                   f'{out_path} was not written')
    return {'map': str(Path(out_path)), 'source': source.describe(),
            'entries': writer.entries - first_entry, 'entries_total': writer.entries,
            'skipped_no_pose': source.skipped_no_pose, 'skipped_unreadable': source.skipped_bad,
            **stats,
            'seconds': round(time.perf_counter() - t0, 3)}


def write_map_from_clouds(path: str | Path, encoder: Callable, fingerprint: str,
                          level_dims: list[int], preprocessor, clouds, T_map_body, stamps_ns,
                          source: str) -> Path:
    """Encode in-memory clouds ((N, 3) float32 body frame, with (4, 4) T_map_body and int ns
    stamps) one by one and write them as a new map database at ``path``."""
    with MapDatabaseWriter(path, fingerprint, level_dims, source) as writer:
        for pts, T, stamp in zip(clouds, T_map_body, stamps_ns):
            _encode_and_add(writer, encoder, [(preprocessor(pts), T, int(stamp))])
    return Path(path)


def _encode_and_add(writer: MapDatabaseWriter, encoder: Callable,
                    batch: list[tuple[np.ndarray, np.ndarray, int]]) -> None:
    enc = encoder([torch.from_numpy(np.ascontiguousarray(p)) for p, _, _ in batch])
    if enc.batch_size != len(batch):
        raise MapDatabaseError(f'encoder returned {enc.batch_size} descriptors for '
                               f'{len(batch)} clouds')
    desc = enc.global_desc.detach().cpu()
    maps = None if enc.polar_maps is None else enc.polar_maps.detach().cpu()
    for b, (_, T, stamp) in enumerate(batch):
        levels = [lv.to('cpu') for lv in enc.cloud(b)]
        writer.add(levels, desc[b], T, stamp, None if maps is None else maps[b])
