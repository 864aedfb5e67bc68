"""Ground truth for evaluation: map-entry positions and the map's own clouds (for the peers)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from hotfloc_core.errors import InputError

log = logging.getLogger(__name__)


def map_poses(database) -> np.ndarray:
    """(M, 4, 4) float64 T_map_body of every map entry."""
    return np.stack([np.asarray(database.pose(i), dtype=np.float64)
                     for i in range(len(database))]) if len(database) else np.zeros((0, 4, 4))


def map_xy(database) -> np.ndarray:
    """(M, 2) float64 map-frame x/y (metres) of every map entry."""
    return map_poses(database)[:, :2, 3]


def relative_gt(T_map_cand: np.ndarray, T_map_query: np.ndarray) -> np.ndarray:
    """Ground-truth T_cand_query (4, 4) from both map-frame poses."""
    from hotfloc_core.geometry import invert

    return invert(T_map_cand) @ T_map_query


def load_map_clouds(source: str | Path, database, preprocessor, cloud_topic: str | None = None,
                    pose_topic: str | None = None) -> dict[int, np.ndarray]:
    """Re-read the map's source and return {entry index: (N, 3) float32 preprocessed body-frame
    points}, matched to map entries by stamp and pose (entries are a subset when keyframes were
    dropped; aerial tiles share one stamp).

    Raises InputError when no entry of the map can be found in ``source``.
    """
    from hotfloc_core.io import open_source

    by_stamp: dict[int, list[int]] = {}
    for i in range(len(database)):
        by_stamp.setdefault(int(database.stamp(i)), []).append(i)
    poses = map_poses(database)
    clouds: dict[int, np.ndarray] = {}
    for submap, T in open_source(source, cloud_topic, pose_topic):
        ids = by_stamp.get(int(submap.stamp_ns))
        if not ids:
            continue
        # Entries can share a stamp (aerial tiles of one flight): the nearest pose decides.
        d = np.linalg.norm(poses[ids, :3, 3] - np.asarray(T)[:3, 3], axis=1)
        if d.min() > 0.5:
            continue
        i = ids[int(d.argmin())]
        try:
            clouds[i] = preprocessor(submap.points)
        except InputError as exc:
            log.warning('map entry %d: %s', i, exc)
    if not clouds:
        raise InputError(f'{source}: none of the {len(database)} map entries found by stamp; '
                         'is it the source the map was built from?')
    if len(clouds) < len(database):
        log.warning('%s: %d of %d map entries found for the peers', source, len(clouds),
                    len(database))
    return clouds
