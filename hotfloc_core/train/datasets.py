"""Training data over simulator folder datasets: cached preprocessed submaps, positives and
negatives by ground-truth distance, place-recognition batches of positive pairs and
registration pairs with ground-truth ``T_cand_query`` and overlap.

A *world* is one map frame: a simulator run ``OUT`` (all of ``OUT/folders/session_*``) or a single
folder dataset (``DIR/poses.csv`` + ``DIR/submaps/*.npy``). Submaps of different worlds are
always negatives of each other.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import apply, invert, make_transform, quat_to_matrix

log = logging.getLogger(__name__)

CACHE_VERSION = 1


def find_sessions(path: str | Path) -> list[tuple[str, Path]]:
    """Folder-dataset sessions under ``path`` as (world key, session dir), sorted.

    ``path`` is a simulator run (has ``folders/``), a folder of such runs, a folder of
    sessions, or one session.
    """
    p = Path(path)
    runs = sorted(d for d in p.iterdir() if (d / 'folders').is_dir()) if p.is_dir() else []
    if runs and not (p / 'folders').is_dir():
        # Simulator runs write world.json last: skip runs still being generated.
        done = [r for r in runs if (r / 'world.json').is_file()] or runs
        if len(done) < len(runs):
            log.warning('%s: skipping %d unfinished runs', p, len(runs) - len(done))
        return [s for r in done for s in find_sessions(r)]
    if (p / 'poses.csv').is_file():
        world = p.parent.parent if p.parent.name == 'folders' else p
        return [(str(world.resolve()), p)]
    root = p / 'folders' if (p / 'folders').is_dir() else p
    sessions = sorted(d for d in root.iterdir() if (d / 'poses.csv').is_file()) \
        if root.is_dir() else []
    if not sessions:
        raise InputError(f'{p}: no folder dataset (poses.csv + submaps/) found')
    world = root.parent if root.name == 'folders' else root
    return [(str(world.resolve()), s) for s in sessions]


def read_folder_session(session: Path) -> tuple[list[Path], np.ndarray, np.ndarray]:
    """poses.csv (file,stamp_ns,x,y,z,qx,qy,qz,qw) -> (submap files, stamps (N,) int64,
    T_map_body (N, 4, 4) float64)."""
    files, stamps, poses = [], [], []
    with open(session / 'poses.csv', newline='') as fh:
        for row in csv.DictReader(fh):
            files.append(_resolve_submap(session, Path(row['file'])))
            stamps.append(int(row['stamp_ns']))
            q = np.array([float(row[k]) for k in ('qx', 'qy', 'qz', 'qw')])
            t = np.array([float(row[k]) for k in ('x', 'y', 'z')])
            poses.append(make_transform(quat_to_matrix(q), t))
    if not files:
        raise InputError(f'{session}/poses.csv lists no submaps')
    return files, np.asarray(stamps, dtype=np.int64), np.stack(poses)


def _resolve_submap(session: Path, name: Path) -> Path:
    """A poses.csv ``file`` entry: absolute, relative to the session, or inside submaps/."""
    if name.is_absolute():
        return name
    direct = session / name
    return direct if direct.exists() else session / 'submaps' / name.name


def _load_points(path: Path) -> np.ndarray:
    if path.suffix == '.npy':
        return np.load(path, allow_pickle=False).astype(np.float32)[:, :3]
    if path.suffix == '.bin':
        return np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    import open3d as o3d
    return np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float32)


def cached_session(session: Path, preprocessor, cache_dir: str | Path) -> dict[str, np.ndarray]:
    """Preprocess a session once and cache it as npz: points (P, 3) float32 body frame,
    offsets (N+1,) int64, poses (N, 4, 4) float64 T_map_body, stamps (N,) int64."""
    files, stamps, poses = read_folder_session(session)
    key = json.dumps([CACHE_VERSION, str(session.resolve()), len(files),
                      sorted(vars(preprocessor).items())], default=str)
    name = f'{session.name}-{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz'
    path = Path(cache_dir) / name
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    clouds = [preprocessor(_load_points(f)) for f in tqdm(files, desc=f'cache {session.name}',
                                                        leave=False)]
    offsets = np.concatenate([[0], np.cumsum([len(c) for c in clouds])]).astype(np.int64)
    data = {'points': np.concatenate(clouds).astype(np.float32), 'offsets': offsets,
            'poses': poses, 'stamps': stamps}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix('.tmp.npz')
    np.savez(tmp, **data)
    tmp.rename(path)
    return data


class WorldPoses:
    """Ground-truth geometry of entries with ``poses`` (E, 4, 4) T_map_body and ``world`` (E,)
    ids (entries of different worlds are never near each other)."""

    poses: np.ndarray
    world: np.ndarray

    def __len__(self) -> int:
        return len(self.poses)

    def distance(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Ground-truth position distance (metres) between entries i and j (broadcast);
        +inf across worlds."""
        d = np.linalg.norm(self.poses[i, :3, 3] - self.poses[j, :3, 3], axis=-1)
        return np.where(self.world[i] == self.world[j], d, np.inf)

    def neighbours(self, radius_m: float) -> list[np.ndarray]:
        """Per entry, the other entries of its world within ``radius_m`` (int64 arrays)."""
        out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(self)
        for w in np.unique(self.world):
            idx = np.flatnonzero(self.world == w)
            tree = cKDTree(self.poses[idx, :3, 3])
            for a, nb in zip(idx, tree.query_ball_point(self.poses[idx, :3, 3], radius_m)):
                nb = idx[np.asarray(nb, dtype=np.int64)]
                out[a] = nb[nb != a]
        return out


@dataclass
class SubmapSet(WorldPoses):
    """All submaps of some worlds. points: list of (N_i, 3) float32 body frame, metres;
    poses (E, 4, 4) float64 T_map_body; world (E,) int64; session (E,) int64 (global ids)."""

    points: list[np.ndarray]
    poses: np.ndarray
    world: np.ndarray
    session: np.ndarray
    session_names: list[str]

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def load(cls, paths: list[str], preprocessor, cache_dir: str | Path) -> SubmapSet:
        points, poses, world, session, names = [], [], [], [], []
        world_ids: dict[str, int] = {}
        for p in paths:
            for wkey, sdir in find_sessions(p):
                wid = world_ids.setdefault(wkey, len(world_ids))
                data = cached_session(sdir, preprocessor, cache_dir)
                off = data['offsets']
                points += [data['points'][off[i]:off[i + 1]] for i in range(len(off) - 1)]
                poses.append(data['poses'])
                world += [wid] * (len(off) - 1)
                session += [len(names)] * (len(off) - 1)
                names.append(f'{Path(wkey).name}/{sdir.name}')
        if not points:
            raise InputError(f'no submaps found in {paths}')
        return cls(points, np.concatenate(poses), np.asarray(world, dtype=np.int64),
                   np.asarray(session, dtype=np.int64), names)

    def T_cand_query(self, cand: int, query: int) -> np.ndarray:
        """Ground truth mapping query body-frame points into the candidate body frame."""
        return invert(self.poses[cand]) @ self.poses[query]


def batch_masks(dist: np.ndarray, positive_radius_m: float,
                negative_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(B, B) distances -> (pos_mask, neg_mask) bool; the diagonal is neither."""
    eye = np.eye(len(dist), dtype=bool)
    pos = (dist <= positive_radius_m) & ~eye
    neg = dist > negative_radius_m
    return pos, neg


def overlap_ratio(query: np.ndarray, cand: np.ndarray, T_cand_query: np.ndarray,
                  radius_m: float) -> float:
    """Fraction of query points with a candidate point within ``radius_m`` after T_cand_query."""
    if len(query) == 0 or len(cand) == 0:
        return 0.0
    d, _ = cKDTree(cand).query(apply(T_cand_query, query), k=1, distance_upper_bound=radius_m)
    return float(np.isfinite(d).mean())


@dataclass
class PRBatch:
    """One step's batch: ``indices`` (B,) entries (pairs at 2k, 2k+1); masks (B, B) bool;
    ``registration`` list of (query position, candidate position) inside the batch."""

    indices: np.ndarray
    pos_mask: np.ndarray
    neg_mask: np.ndarray
    registration: list[tuple[int, int]]


class PairBatchSampler:
    """Place-recognition batches of ``batch_pairs`` positive pairs from at most two worlds (so
    that hard same-world negatives occur); the first ``registration_pairs`` pairs are chosen
    within ``registration_radius_m`` and serve as registration pairs too.

    ``hard_negatives``: instead of random anchors, each world's anchors are the places nearest
    to a random centre that are at least ``negative_radius_m`` apart, so every anchor's
    same-world negatives are the closest places that still count as different (what Recall@1
    with a few-metre radius has to tell apart)."""

    def __init__(self, data: SubmapSet, batch_pairs: int, positive_radius_m: float,
                 negative_radius_m: float, registration_pairs: int = 0,
                 registration_radius_m: float = 5.0, hard_negatives: bool = False) -> None:
        self.data = data
        self.hard_negatives = hard_negatives
        self.batch_pairs = batch_pairs
        self.positive_radius_m = positive_radius_m
        self.negative_radius_m = negative_radius_m
        self.registration_pairs = min(registration_pairs, batch_pairs)
        self.pos = data.neighbours(positive_radius_m)
        self.reg = data.neighbours(min(registration_radius_m, positive_radius_m))
        self.worlds = [np.flatnonzero((data.world == w) & np.array([len(p) > 0 for p in self.pos]))
                       for w in np.unique(data.world)]
        self.worlds = [w for w in self.worlds if len(w)]
        if not self.worlds:
            raise InputError(f'no submap has a positive within {positive_radius_m} m')

    def sample(self, rng: np.random.Generator) -> PRBatch:
        chosen = rng.choice(len(self.worlds), size=min(2, len(self.worlds)), replace=False)
        if self.hard_negatives:
            share = [self.batch_pairs - self.batch_pairs // 2, self.batch_pairs // 2]
            anchors = np.concatenate([
                _nearest_spread(self.data, self.worlds[w], n, self.negative_radius_m, rng)
                for w, n in zip(chosen, share[:len(chosen)])])
            if len(anchors) < self.batch_pairs:     # a world too small for a full chain
                pool = np.concatenate([self.worlds[w] for w in chosen])
                anchors = np.concatenate([anchors, rng.choice(
                    pool, size=self.batch_pairs - len(anchors))])
        else:
            pool = np.concatenate([self.worlds[w] for w in chosen])
            anchors = rng.choice(pool, size=self.batch_pairs,
                                 replace=len(pool) < self.batch_pairs)
        indices, registration = [], []
        for k, a in enumerate(anchors):
            for_reg = k < self.registration_pairs and len(self.reg[a]) > 0
            cands = self.reg[a] if for_reg else self.pos[a]
            other = cands[self.data.session[cands] != self.data.session[a]]
            cands = other if len(other) and rng.random() < 0.75 else cands
            indices += [int(a), int(rng.choice(cands))]
            if k < self.registration_pairs:
                registration.append((2 * k, 2 * k + 1))
        idx = np.asarray(indices, dtype=np.int64)
        dist = self.data.distance(idx[:, None], idx[None, :])
        pos, neg = batch_masks(dist, self.positive_radius_m, self.negative_radius_m)
        return PRBatch(idx, pos, neg, registration)


def _nearest_spread(data: SubmapSet, pool: np.ndarray, n: int, min_gap_m: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Up to n entries of ``pool`` around a random centre, nearest first, each at least
    ``min_gap_m`` from every one already taken (so they are each other's negatives)."""
    centre = rng.choice(pool)
    order = pool[np.argsort(data.distance(pool, np.full(len(pool), centre)), kind='stable')]
    taken: list[int] = []
    for i in order:
        if not taken or data.distance(np.full(len(taken), i), np.asarray(taken)).min() \
                >= min_gap_m:
            taken.append(int(i))
            if len(taken) == n:
                break
    return np.asarray(taken, dtype=np.int64)


def cap_points(points: np.ndarray, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """Random subset of at most ``max_points`` points (order preserved)."""
    if len(points) <= max_points:
        return points
    return points[np.sort(rng.choice(len(points), max_points, replace=False))]
