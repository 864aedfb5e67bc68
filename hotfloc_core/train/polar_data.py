"""Cached polar BEV images of training / validation worlds for the polar descriptor stage.

Every folder-dataset session is preprocessed once with the inference ``Preprocessor``
(``datasets.cached_session``) and binned once with ``polar_bev``; the images are cached as npz
(float16) beside the preprocessed clouds, keyed by the BEV settings.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.errors import InputError
from hotfloc_core.model.polar import BEV_CHANNELS, SLICE_EDGES_M, polar_bev
from hotfloc_core.train.datasets import WorldPoses, cached_session, find_sessions

log = logging.getLogger(__name__)

BEV_CACHE_VERSION = 1


def bev_settings(polar_cfg) -> dict:
    return {'rings': int(polar_cfg.rings), 'sectors': int(polar_cfg.sectors),
            'max_radius_m': float(polar_cfg.max_radius_m), 'channels': BEV_CHANNELS,
            'slices': list(SLICE_EDGES_M), 'version': BEV_CACHE_VERSION}


def cached_session_bev(session: Path, preprocessor, polar_cfg, cache_dir: str | Path
                       ) -> dict[str, np.ndarray]:
    """BEV images (N, C, R, S) float16 and poses (N, 4, 4) float64 T_map_body of a session."""
    key = json.dumps([str(session.resolve()), bev_settings(polar_cfg),
                      sorted(vars(preprocessor).items())], default=str)
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    path = Path(cache_dir) / f'{session.name}-bev-{digest}.npz'
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    data = cached_session(session, preprocessor, cache_dir)
    off = data['offsets']
    s = bev_settings(polar_cfg)
    bev = np.stack([polar_bev(torch.from_numpy(data['points'][off[i]:off[i + 1]]), s['rings'],
                              s['sectors'], s['max_radius_m']).numpy()
                    for i in range(len(off) - 1)]).astype(np.float16)
    out = {'bev': bev, 'poses': data['poses']}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix('.tmp.npz')
    np.savez(tmp, **out)
    tmp.rename(path)
    return out


def aerial_sessions(sessions: list[tuple[str, Path]]) -> list[tuple[str, Path]]:
    """(world key, aerial dir) of every world among ``sessions`` that has ALS tiles
    (``<world>/aerial/poses.csv``, as the simulator writes them)."""
    worlds = dict.fromkeys(w for w, _ in sessions)
    return [(w, Path(w) / 'aerial') for w in worlds
            if (Path(w) / 'aerial' / 'poses.csv').is_file()]


@dataclass
class BevSet(WorldPoses):
    """BEV images of some worlds: bev (E, C, R, S) float16 torch; poses (E, 4, 4) float64
    T_map_body; world, session (E,) int64 (global ids); aerial (E,) bool: the entry is an
    aerial (ALS) tile, not a ground submap (None = all ground)."""

    bev: torch.Tensor
    poses: np.ndarray
    world: np.ndarray
    session: np.ndarray
    aerial: np.ndarray | None = None

    @property
    def is_aerial(self) -> np.ndarray:
        return np.zeros(len(self), bool) if self.aerial is None else self.aerial

    @classmethod
    def load(cls, paths: list[str], preprocessor, polar_cfg, cache_dir: str | Path,
             progress: bool = True, aerial: bool = False) -> BevSet:
        """``aerial``: also load the ALS tiles of every world that has them (an extra session
        per world, ``is_aerial`` True); without any, an InputError."""
        sessions = [s for p in paths for s in find_sessions(p)]
        if not sessions:
            raise InputError(f'no folder-dataset sessions in {paths}')
        tiles = aerial_sessions(sessions) if aerial else []
        if aerial and not tiles:
            raise InputError(f'no aerial tiles (<world>/aerial/poses.csv) in {paths}')
        bevs, poses, world, session, is_aerial = [], [], [], [], []
        world_ids: dict[str, int] = {}
        jobs = [(w, s, False) for w, s in sessions] + [(w, s, True) for w, s in tiles]
        for k, (wkey, sdir, air) in enumerate(tqdm(jobs, desc='BEV cache', unit='session',
                                                   disable=not progress)):
            data = cached_session_bev(sdir, preprocessor, polar_cfg, cache_dir)
            n = len(data['poses'])
            bevs.append(torch.from_numpy(data['bev']))
            poses.append(data['poses'])
            world += [world_ids.setdefault(wkey, len(world_ids))] * n
            session += [k] * n
            is_aerial += [air] * n
        return cls(torch.cat(bevs), np.concatenate(poses), np.asarray(world, np.int64),
                   np.asarray(session, np.int64), np.asarray(is_aerial, bool))


def cross_session_split(data: BevSet, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(database, queries) entry indices: database = each world's first session; queries =
    every later-session entry with a database entry within ``radius_m`` (the trainer's and
    bench/train_validate.py's validation protocol, all queries)."""
    ground = ~data.is_aerial
    first = {int(w): int(data.session[(data.world == w) & ground].min())
             for w in np.unique(data.world[ground])}
    is_db = np.array([bool(ground[i]) and data.session[i] == first[int(data.world[i])]
                      for i in range(len(data))], bool)
    db, cand = np.flatnonzero(is_db), np.flatnonzero(~is_db & ground)
    if len(cand) == 0 or len(db) == 0:
        raise InputError('validation needs worlds with at least two sessions')
    near = data.distance(cand[:, None], db[None, :]).min(1) <= radius_m
    return db, cand[near]


def cross_source_split(data: BevSet, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(database, queries): database = every aerial tile (all worlds pooled); queries = every
    ground entry with a tile of its world within ``radius_m`` (the cross-source benchmarks'
    protocol: ground submaps localised in an ALS map)."""
    air = data.is_aerial
    db, cand = np.flatnonzero(air), np.flatnonzero(~air)
    if len(db) == 0 or len(cand) == 0:
        raise InputError('cross-source validation needs worlds with aerial tiles')
    near = data.distance(cand[:, None], db[None, :]).min(1) <= radius_m
    return db, cand[near]
