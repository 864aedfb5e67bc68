"""Wild-Places and CS-Wild-Places as distributed: layout detection, readers, published splits.

Wild-Places (Knights et al., ICRA 2023) sequence folder::

    SEQ/Clouds/<timestamp>.pcd              submaps, body frame, metres
    SEQ/Clouds_downsampled/<timestamp>.pcd  the same submaps voxel-downsampled
    SEQ/poses.csv                           timestamp,x,y,z,qx,qy,qz,qw (sequence frame)
    SEQ/poses_aligned.csv                   the same, aligned across one environment's sequences

(``poses_fixed.csv`` / ``poses_aligned_fixed.csv``, written by HOTFormerLoc's
fix_broken_timestamps.py, are preferred when present.) Sequences sit in ``ROOT/Venman/V-0N`` and
``ROOT/Karawatha/K-0N`` (newer release, optionally under ``ROOT/data``) or ``ROOT/V-0N`` (first
release). CS-Wild-Places (Griffiths et al., CVPR 2025) folder::

    ROOT/<Karawatha|Venman|QCAT|Samford>/<..._ground_...|..._aerial_...>/clouds/<timestamp>.pcd
    ROOT/<split>/<folder>/poses.csv         timestamp,x,y,z,qx,qy,qz,qw (UTM frame)

Rows are matched to cloud files by the timestamp string, then by its value, then (the
distributed CSVs have some broken timestamps, see HOTFormerLoc fix_broken_timestamps.py) by
position when the CSV and the folder hold as many entries. Stamps come from the file names.

The split rules (test regions, buffers, thresholds, database/query pairs) are those of the
reference scripts, rebuilt here from the poses; docs/wild_places.md lists them and what is
assumed. No pickle is read or written.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import make_transform, matrix_to_quat, quat_to_matrix
from hotfloc_core.io.pcd import read_pcd

log = logging.getLogger(__name__)

WP_POSE_FILES = ('poses_aligned_fixed.csv', 'poses_aligned.csv', 'poses_fixed.csv', 'poses.csv')
WP_CLOUD_DIRS = ('Clouds_downsampled', 'Clouds')
CS_CLOUD_DIR = 'clouds'
CS_POSE_FILE = 'poses.csv'
POSE_COLUMNS = ('timestamp', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')

WP_LAYOUT = ('Wild-Places sequence: SEQ/Clouds/ or SEQ/Clouds_downsampled/ holding '
             '<timestamp>.pcd, and SEQ/poses_aligned.csv or SEQ/poses.csv with header '
             'timestamp,x,y,z,qx,qy,qz,qw')
CS_LAYOUT = ('CS-Wild-Places folder: SPLIT/<name with ground or aerial>/clouds/<timestamp>.pcd '
             'and SPLIT/<name>/poses.csv with header timestamp,x,y,z,qx,qy,qz,qw')

# --- published split geometry --------------------------------------------------------------
# Wild-Places test regions (aligned frame, metres), as in the evaluation split scripts of
# Wild-Places (eval/generate_splits/utils.py) and HOTFormerLoc (datasets/WildPlaces/utils.py).
WP_TEST_REGIONS: dict[str, list[list[tuple[float, float]]]] = {
    'Venman': [[(-468, -82), (-468, 44), (-314, 44), (-305, 12), (-192, 44), (-192, -82)],
               [(-78, -171), (-78, -215), (-305, -215), (-305, -171)],
               [(-62, 70), (95, 70), (142, 0), (140, -142), (-62, -142)]],
    'Karawatha': [[(-150, 8), (300, 8), (300, -210), (-150, -210)],
                  [(-215, 618), (-74, 618), (-74, 423), (-215, 423)],
                  [(-513, 300), (-513, 37), (-321, 37), (-321, 300)]],
}
# Training exclusion buffers: circles of 30 m (generate_splits/training_sets.py).
WP_BUFFER_RADIUS_M = 30.0
WP_BUFFERS: dict[str, list[tuple[float, float]]] = {
    'Venman': [(-63, 40), (114, -143), (-77, -205), (-310, -171), (-433, -82), (-189, 12)],
    'Karawatha': [(-216, 606), (-98, 428), (-316, 260), (-321, 63), (-149, -22), (300, -134)],
}
WP_TRAIN_SEQUENCES = 2          # the first two sequences (sorted) of each environment
WP_EVAL_RADIUS_M = 3.0          # inter- and intra-sequence retrieval threshold
WP_INTRA_TIME_S = 600.0         # intra-sequence: revisits older than this only
WP_INTRA_SEQUENCES = ('V-03', 'V-04', 'K-03', 'K-04')

# CS-Wild-Places test regions (UTM, metres): HOTFormerLoc generate_train_test_tuples.py.
CS_TEST_REGIONS: dict[str, list[list[tuple[float, float]]]] = {
    'QCAT': [[(490500, 6955000), (490500, 6956000), (491500, 6956000), (491500, 6955000)]],
    'Samford': [[(487000, 6969000), (487000, 6971000), (489000, 6971000), (489000, 6969000)]],
    'Karawatha': [
        [(507018.60467, 6942659.3756), (507468.60473, 6942659.6724),
         (507468.74853, 6942441.6724), (507018.74850, 6942441.3756)],
        [(506953.20227, 6943269.3327), (507094.20227, 6943269.4257),
         (507094.33093, 6943074.4257), (506953.33090, 6943074.3327)],
        [(506655.41198, 6942951.1361), (506655.58551, 6942688.1361),
         (506847.58554, 6942688.2628), (506847.41204, 6942951.2627)]],
    'Venman': [
        [(519331.85162354, 6943652.20440674), (519331.19000244, 6943778.20266724),
         (519485.18786621, 6943779.01129150), (519494.35580444, 6943747.05899048),
         (519607.18621826, 6943779.65188599), (519607.84783936, 6943653.65362549)],
        [(519722.31359863, 6943565.25347900), (519722.54461670, 6943521.25408936),
         (519495.54779053, 6943520.06213379), (519495.31674194, 6943564.06152344)],
        [(519737.04788208, 6943806.33413696), (519894.04573059, 6943807.15850830),
         (519941.41265869, 6943737.40628052), (519940.15832520, 6943595.39773560),
         (519738.16110229, 6943594.33709717)]],
}
CS_BUFFER_M = 30.0              # training excludes submaps within this of a test query
CS_RADII_M = (10.0, 30.0)
CS_BASELINE_SPLITS = ('Karawatha', 'Venman')
CS_UNSEEN_SPLITS = ('QCAT', 'Samford')


@dataclass
class Sequence:
    """One distributed sequence: files, stamps (ns), T_map_body (N, 4, 4) float64."""

    name: str
    env: str
    kind: str                   # 'wild-places' | 'cs-ground' | 'cs-aerial'
    path: Path
    poses_file: Path
    cloud_dir: Path
    files: list[Path]
    stamps_ns: np.ndarray
    poses: np.ndarray
    matched_by: str = 'name'

    def __len__(self) -> int:
        return len(self.files)

    @property
    def xy(self) -> np.ndarray:
        return self.poses[:, :2, 3]

    @property
    def seconds(self) -> np.ndarray:
        return self.stamps_ns.astype(np.float64) * 1e-9

    def describe(self) -> str:
        label = {'wild-places': 'Wild-Places sequence', 'cs-ground': 'CS-Wild-Places ground',
                 'cs-aerial': 'CS-Wild-Places aerial'}[self.kind]
        return (f'{label} {self.env}/{self.name} ({len(self)} submaps, '
                f'{self.cloud_dir.name}/ + {self.poses_file.name})')


@dataclass
class Layout:
    """What a path holds: ``kind`` 'wild-places' | 'cs-wild-places' and its sequences."""

    kind: str
    root: Path
    sequences: list[Sequence] = field(default_factory=list)

    def describe(self) -> str:
        envs = sorted({s.env for s in self.sequences})
        if len(self.sequences) == 1:
            return self.sequences[0].describe()
        name = 'Wild-Places' if self.kind == 'wild-places' else 'CS-Wild-Places'
        return (f'{name} {self.root} ({len(self.sequences)} sequences in {", ".join(envs)}, '
                f'{sum(len(s) for s in self.sequences)} submaps)')

    def envs(self) -> dict[str, list[Sequence]]:
        out: dict[str, list[Sequence]] = {}
        for s in self.sequences:
            out.setdefault(s.env, []).append(s)
        return {k: sorted(v, key=lambda s: s.name) for k, v in sorted(out.items())}


# --- poses CSV -------------------------------------------------------------------------------

_STAMP = re.compile(r'^\s*(\d+)(?:\.(\d*))?\s*$')


def stamp_ns(text: str) -> int | None:
    """Decimal seconds string ('1624324582.123456') -> int ns exactly; None if not one."""
    m = _STAMP.match(str(text))
    if not m:
        return None
    frac = (m.group(2) or '')[:9].ljust(9, '0')
    return int(m.group(1)) * 1_000_000_000 + int(frac)


def write_poses_csv(path: str | Path, timestamps: list[str], poses: np.ndarray) -> Path:
    """timestamp,x,y,z,qx,qy,qz,qw rows as distributed (timestamps written verbatim)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with p.open('w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(POSE_COLUMNS)
        for ts, T in zip(timestamps, poses):
            q = matrix_to_quat(np.asarray(T)[:3, :3])
            w.writerow([ts, *(f'{v:.6f}' for v in np.asarray(T)[:3, 3]),
                        *(f'{v:.9f}' for v in q)])
    return p


def _csv_header(path: Path) -> list[str]:
    try:
        with path.open(newline='') as fh:
            return [h.strip() for h in next(csv.reader(fh), [])]
    except (OSError, UnicodeDecodeError):
        return []


def _read_rows(path: Path) -> tuple[list[str], np.ndarray]:
    """(timestamp strings, T (N, 4, 4)) from a timestamp,x,y,z,qx,qy,qz,qw CSV."""
    with path.open(newline='') as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        missing = [c for c in POSE_COLUMNS if c not in header]
        if missing:
            raise InputError(f'{path}: header {header} lacks {missing}; expected '
                             f'{",".join(POSE_COLUMNS)}')
        idx = [header.index(c) for c in POSE_COLUMNS]
        stamps, poses = [], []
        for line_no, rec in enumerate(reader, start=2):
            if not rec or all(not c.strip() for c in rec):
                continue
            try:
                vals = np.array([float(rec[i]) for i in idx[1:]])
                ts = rec[idx[0]].strip()
            except (ValueError, IndexError) as exc:
                raise InputError(f'{path}:{line_no}: {exc}') from exc
            if not np.isfinite(vals).all() or np.linalg.norm(vals[3:]) < 1e-9:
                raise InputError(f'{path}:{line_no}: non-finite value or zero quaternion')
            stamps.append(ts)
            poses.append(make_transform(quat_to_matrix(vals[3:]), vals[:3]))
    if not stamps:
        raise InputError(f'{path}: no pose rows')
    return stamps, np.stack(poses)


def _match_files(csv_path: Path, cloud_dir: Path, stamps: list[str]
                 ) -> tuple[list[Path], str]:
    files = sorted((f for f in cloud_dir.iterdir() if f.suffix.lower() == '.pcd'),
                   key=lambda f: (stamp_ns(f.stem) is None, stamp_ns(f.stem) or 0, f.name))
    if not files:
        raise InputError(f'{cloud_dir}: no .pcd submaps; expected <timestamp>.pcd files')
    by_name = {f.stem: f for f in files}
    if all(s in by_name for s in stamps):
        return [by_name[s] for s in stamps], 'name'
    values = np.array([stamp_ns(f.stem) if stamp_ns(f.stem) is not None else -1
                       for f in files], dtype=np.int64)
    out: list[Path] = []
    for s in stamps:
        v = stamp_ns(s)
        j = int(np.abs(values - v).argmin()) if v is not None else -1
        if j < 0 or abs(int(values[j]) - v) > 1_000_000:          # 1 ms
            break
        out.append(files[j])
    if len(out) == len(stamps) and len(set(out)) == len(out):
        return out, 'value'
    if len(files) == len(stamps):
        log.warning('%s: timestamps do not name the files in %s/; matching rows to the sorted '
                    'files by position (as HOTFormerLoc fix_broken_timestamps.py does)',
                    csv_path, cloud_dir.name)
        return files, 'position'
    first = next(s for s in stamps if s not in by_name)
    raise InputError(f'{csv_path}: row timestamp {first!r} has no submap {cloud_dir}/{first}.pcd '
                     f'({len(stamps)} rows, {len(files)} files)')


def read_sequence(path: str | Path, poses_name: str | None = None,
                  clouds_name: str | None = None, env: str | None = None) -> Sequence:
    """One Wild-Places or CS-Wild-Places sequence folder (layout: module docstring)."""
    p = Path(path)
    if not p.is_dir():
        raise InputError(f'{p}: no such directory; expected a {WP_LAYOUT}')
    cs = (p / CS_CLOUD_DIR).is_dir() and not any((p / d).is_dir() for d in WP_CLOUD_DIRS)
    if cs:
        cloud_dir = p / (clouds_name or CS_CLOUD_DIR)
        csv_path = p / (poses_name or CS_POSE_FILE)
        if not csv_path.is_file():
            raise InputError(f'{p}: missing {csv_path.name}; expected a {CS_LAYOUT}')
        low = p.name.lower()
        kind = 'cs-aerial' if 'aerial' in low else 'cs-ground'
        if 'aerial' not in low and 'ground' not in low:
            log.warning('%s: name has neither "ground" nor "aerial"; read as ground', p)
    else:
        kind = 'wild-places'
        csvs = [p / n for n in ((poses_name,) if poses_name else WP_POSE_FILES)
                if (p / n).is_file()]
        dirs = [p / d for d in ((clouds_name,) if clouds_name else WP_CLOUD_DIRS)
                if (p / d).is_dir()]
        if not csvs:
            want = poses_name or ' or '.join(WP_POSE_FILES)
            raise InputError(f'{p}: missing {want}; expected a {WP_LAYOUT}')
        if not dirs:
            if 'ground' in p.name.lower() or 'aerial' in p.name.lower():
                raise InputError(f'{p}: missing {clouds_name or CS_CLOUD_DIR}/; expected a '
                                 f'{CS_LAYOUT}')
            want = clouds_name or ' or '.join(WP_CLOUD_DIRS)
            raise InputError(f'{p}: missing {want}/; expected a {WP_LAYOUT}')
        csv_path = csvs[0]
        # poses_aligned* pair with Clouds_downsampled, poses* with Clouds (reference scripts).
        if not clouds_name and 'aligned' not in csv_path.name and (p / 'Clouds').is_dir():
            dirs = [p / 'Clouds']
        cloud_dir = dirs[0]
    if not cloud_dir.is_dir():
        raise InputError(f'{p}: missing {cloud_dir.name}/; expected a '
                         f'{CS_LAYOUT if cs else WP_LAYOUT}')
    stamps, poses = _read_rows(csv_path)
    files, how = _match_files(csv_path, cloud_dir, stamps)
    ns = [stamp_ns(f.stem) for f in files]
    stamps_ns = np.array([v if v is not None else i for i, v in enumerate(ns)], dtype=np.int64)
    return Sequence(p.name, env or _env_of(p), kind, p, csv_path, cloud_dir, files, stamps_ns,
                    poses, how)


def _env_of(p: Path) -> str:
    for name in (p.parent.name, p.name):
        for env in ('Venman', 'Karawatha', 'QCAT', 'Samford'):
            if env.lower() in name.lower():
                return env
    m = re.search(r'(^|[_-])([VK])-\d+', p.name)
    if m:
        return 'Venman' if m.group(2) == 'V' else 'Karawatha'
    return p.parent.name or p.name


def _is_sequence_dir(p: Path) -> bool:
    if any((p / d).is_dir() for d in WP_CLOUD_DIRS):
        return True
    if (p / CS_CLOUD_DIR).is_dir() and ((p / CS_POSE_FILE).is_file() or 'ground' in
                                        p.name.lower() or 'aerial' in p.name.lower()):
        return True
    return any(_csv_header(p / n)[:1] == ['timestamp'] for n in WP_POSE_FILES
               if (p / n).is_file())


def is_wild_places(path: str | Path) -> bool:
    """Whether ``path`` is (or holds, up to three levels down) a (CS-)Wild-Places sequence."""
    return bool(_find_sequence_dirs(Path(path), 3, probe=True))


def _find_sequence_dirs(p: Path, depth: int, probe: bool = False) -> list[Path]:
    if not p.is_dir():
        return []
    if _is_sequence_dir(p):
        return [p]
    if depth == 0 or (p / 'poses.csv').is_file() or (p / 'metadata.yaml').is_file():
        return []
    out: list[Path] = []
    try:
        children = sorted(c for c in p.iterdir() if c.is_dir() and not c.name.startswith('.'))
    except OSError:
        return []
    for c in children:
        out += _find_sequence_dirs(c, depth - 1, probe)
        if probe and out:
            return out
    return out


def open_layout(path: str | Path, poses_name: str | None = None,
                clouds_name: str | None = None) -> Layout:
    """Every sequence at or under ``path`` (a sequence, an environment / split, or a root)."""
    p = Path(path)
    dirs = _find_sequence_dirs(p, 3)
    if not dirs:
        raise InputError(f'{p}: no Wild-Places or CS-Wild-Places sequence found; expected a '
                         f'{WP_LAYOUT}, or a {CS_LAYOUT}')
    seqs = [read_sequence(d, poses_name, clouds_name) for d in dirs]
    kinds = {'wild-places' if s.kind == 'wild-places' else 'cs-wild-places' for s in seqs}
    if len(kinds) > 1:
        raise InputError(f'{p}: holds both Wild-Places and CS-Wild-Places sequences; point at '
                         'one of them')
    layout = Layout(kinds.pop(), p, seqs)
    if layout.kind == 'cs-wild-places':
        first = read_pcd(seqs[0].files[0])
        if len(first) and float(np.abs(first).max()) <= 1.0 + 1e-6:
            log.warning('%s: points lie in [-1, 1]: the normalised CS-Wild-Places set? Use the '
                        'unnormalised submaps (metres)', seqs[0].files[0])
    return layout


# --- splits ----------------------------------------------------------------------------------

def in_polygon(xy: np.ndarray, poly: list[tuple[float, float]]) -> np.ndarray:
    """(N, 2) points -> (N,) bool, inside the simple polygon (ray casting; edges excluded up
    to floating point, like shapely's ``contains``)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(poly, dtype=np.float64)
    x, y = xy[:, 0:1], xy[:, 1:2]
    x0, y0 = v[:, 0][None], v[:, 1][None]
    x1, y1 = np.roll(v[:, 0], -1)[None], np.roll(v[:, 1], -1)[None]
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide='ignore', invalid='ignore'):
        xint = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (crosses & (x < xint)).sum(axis=1) % 2 == 1


def in_regions(xy: np.ndarray, regions: list[list[tuple[float, float]]]) -> np.ndarray:
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(xy), bool)
    for poly in regions:
        out |= in_polygon(xy, poly)
    return out


def wild_places_split(env: str, xy: np.ndarray) -> np.ndarray:
    """(N,) str 'test' | 'buffer' | 'train' per aligned-frame position (training_sets.py)."""
    if env not in WP_TEST_REGIONS:
        raise InputError(f'no Wild-Places test regions for environment {env!r} '
                         f'(known: {", ".join(WP_TEST_REGIONS)})')
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    test = in_regions(xy, WP_TEST_REGIONS[env])
    centres = np.asarray(WP_BUFFERS[env], dtype=np.float64)
    d = np.linalg.norm(xy[:, None, :] - centres[None], axis=2)
    buffer = (d < WP_BUFFER_RADIUS_M).any(axis=1) & ~test
    return np.where(test, 'test', np.where(buffer, 'buffer', 'train'))


def cs_split(layout_env: list[Sequence], env: str) -> dict[str, np.ndarray]:
    """{sequence name: (N,) 'test' | 'buffer' | 'train'} for one CS-Wild-Places split: ground
    submaps inside the test regions are test queries; any submap within 30 m of a test query
    is buffer (generate_train_test_tuples.py)."""
    from scipy.spatial import cKDTree

    if env not in CS_TEST_REGIONS:
        raise InputError(f'no CS-Wild-Places test regions for split {env!r} '
                         f'(known: {", ".join(CS_TEST_REGIONS)})')
    test = {s.name: (in_regions(s.xy, CS_TEST_REGIONS[env]) if s.kind == 'cs-ground'
                     else np.zeros(len(s), bool)) for s in layout_env}
    q = np.concatenate([s.xy[test[s.name]] for s in layout_env] or [np.zeros((0, 2))])
    tree = cKDTree(q) if len(q) else None
    out = {}
    for s in layout_env:
        near = np.zeros(len(s), bool)
        if tree is not None:
            d, _ = tree.query(s.xy, k=1, distance_upper_bound=CS_BUFFER_M)
            near = d <= CS_BUFFER_M
        out[s.name] = np.where(test[s.name], 'test', np.where(near, 'buffer', 'train'))
    return out


@dataclass
class EvalPair:
    """One database/query evaluation: indices into the two sequences."""

    env: str
    database: Sequence
    db_index: np.ndarray
    query: Sequence
    query_index: np.ndarray


def inter_sequence_pairs(layout: Layout) -> list[EvalPair]:
    """Wild-Places inter-sequence: per environment every ordered pair (database i = all of
    sequence i, queries = test-region submaps of sequence j != i). CS-Wild-Places: per split,
    database = every aerial submap, queries = test-region ground submaps of each ground
    sequence."""
    pairs = []
    for env, seqs in layout.envs().items():
        if layout.kind == 'wild-places':
            tests = {s.name: np.flatnonzero(wild_places_split(env, s.xy) == 'test')
                     for s in seqs}
            for db in seqs:
                for q in seqs:
                    if q is not db and len(tests[q.name]):
                        pairs.append(EvalPair(env, db, np.arange(len(db)), q, tests[q.name]))
        else:
            split = cs_split(seqs, env)
            aerial = [s for s in seqs if s.kind == 'cs-aerial']
            for db in aerial:
                for q in seqs:
                    idx = np.flatnonzero(split[q.name] == 'test')
                    if q.kind == 'cs-ground' and len(idx):
                        pairs.append(EvalPair(env, db, np.arange(len(db)), q, idx))
    return pairs


def training_indices(layout: Layout) -> dict[str, list[tuple[Sequence, np.ndarray]]]:
    """{env: [(sequence, indices of its training submaps)]} by the published training split:
    Wild-Places the first two sequences of each environment outside test regions and buffers;
    CS-Wild-Places every submap of the baseline splits outside test regions and buffers."""
    out: dict[str, list[tuple[Sequence, np.ndarray]]] = {}
    for env, seqs in layout.envs().items():
        if layout.kind == 'wild-places':
            for s in seqs[:WP_TRAIN_SEQUENCES]:
                idx = np.flatnonzero(wild_places_split(env, s.xy) == 'train')
                out.setdefault(env, []).append((s, idx))
        elif env in CS_BASELINE_SPLITS:
            split = cs_split(seqs, env)
            for s in seqs:
                out.setdefault(env, []).append((s, np.flatnonzero(split[s.name] == 'train')))
    return out


def test_indices(layout: Layout) -> dict[str, list[tuple[Sequence, np.ndarray]]]:
    """{env: [(sequence, indices of its test-region submaps)]}: validation data for training
    (Wild-Places: the training sequences' test-region submaps, the reference's
    testing_wild-places set; CS-Wild-Places: ground test queries plus the aerial database)."""
    out: dict[str, list[tuple[Sequence, np.ndarray]]] = {}
    for env, seqs in layout.envs().items():
        if layout.kind == 'wild-places':
            for s in seqs[:WP_TRAIN_SEQUENCES]:
                out.setdefault(env, []).append(
                    (s, np.flatnonzero(wild_places_split(env, s.xy) == 'test')))
        elif env in CS_BASELINE_SPLITS:
            split = cs_split(seqs, env)
            for s in seqs:
                idx = np.flatnonzero(split[s.name] == 'test') if s.kind == 'cs-ground' else \
                    np.arange(len(s))
                out.setdefault(env, []).append((s, idx))
    return out


def intra_sequence_recall(desc: np.ndarray, xy: np.ndarray, seconds: np.ndarray,
                          radius_m: float = WP_EVAL_RADIUS_M,
                          time_s: float = WP_INTRA_TIME_S, max_n: int = 25) -> dict:
    """Wild-Places intra-sequence protocol (eval/intra-sequence-wildcross.py): a query is a
    submap at least ``time_s`` after the start; its database is every submap up to and
    including the first one later than (query time - ``time_s``); it is a revisit when one of
    them lies within ``radius_m`` and the database holds more than ``max_n`` submaps.
    Recall@N over revisits, by L2 descriptor distance. Returns recall_at_1, recall_at_5,
    num_revisits, num_queries."""
    desc = np.asarray(desc, dtype=np.float32)
    xy = np.asarray(xy, dtype=np.float64)
    t = np.asarray(seconds, dtype=np.float64)
    hits = np.zeros(max_n)
    revisits = queries = 0
    for q in range(len(t)):
        if t[q] - t[0] - time_s < 0:
            continue
        queries += 1
        later = np.flatnonzero(t > t[q] - time_s)
        tt = int(later[0]) + 1
        dw = np.linalg.norm(xy[:tt] - xy[q], axis=1)
        if not ((dw < radius_m).any() and tt > max_n):
            continue
        revisits += 1
        de = np.linalg.norm(desc[:tt] - desc[q], axis=1)
        top = np.argsort(de, kind='stable')[:max_n]
        ok = np.flatnonzero(dw[top] <= radius_m)
        if len(ok):
            hits[ok[0]:] += 1
    rec = hits / revisits if revisits else np.full(max_n, np.nan)
    return {'recall_at_1': float(rec[0]) if revisits else None,
            'recall_at_5': float(rec[4]) if revisits else None,
            'num_revisits': revisits, 'num_queries': queries}


# --- adapters for the rest of the pipeline -----------------------------------------------------

def folder_rows(layout: Layout, subset: dict[str, np.ndarray] | None = None) -> list:
    """FolderRow list (file, stamp, T_map_body) of every sequence (or ``subset``: {sequence
    path: indices}), for io.SubmapSource. A Wild-Places root with both environments cannot be
    one map frame: InputError."""
    from hotfloc_core.io.folders import FolderRow

    if layout.kind == 'wild-places' and len(layout.envs()) > 1:
        raise InputError(f'{layout.root}: holds the environments {", ".join(layout.envs())}, '
                         'each its own map frame; point at one environment folder (or one '
                         'sequence)')
    rows = []
    for s in layout.sequences:
        idx = range(len(s)) if subset is None else subset.get(str(s.path), [])
        rows += [FolderRow(s.files[i], int(s.stamps_ns[i]), s.poses[i]) for i in idx]
    return rows


def write_training_folders(path: str | Path, cache_dir: str | Path, split: str) -> list[str]:
    """Folder datasets (hotfloc_core/io/folders.py format, absolute submap paths) of the
    training (``split`` 'train') or test-region ('test') submaps of the layout at ``path``,
    written under ``cache_dir``: one world per environment, one session per sequence.
    Returns the world folders for ``train.data`` / ``train.val_data``."""
    layout = open_layout(path)
    picks = training_indices(layout) if split == 'train' else test_indices(layout)
    if not picks:
        raise InputError(f'{path}: no {split} split (CS-Wild-Places trains on '
                         f'{", ".join(CS_BASELINE_SPLITS)} only)')
    key = hashlib.sha1(str(Path(path).resolve()).encode()).hexdigest()[:10]
    base = Path(cache_dir) / f'{layout.kind}-{split}-{key}'
    worlds = []
    for env, items in picks.items():
        world = base / env
        for seq, idx in items:
            if not len(idx):
                continue
            sdir = world / 'folders' / seq.name
            sdir.mkdir(parents=True, exist_ok=True)
            with (sdir / 'poses.csv').open('w', newline='') as fh:
                w = csv.writer(fh)
                w.writerow(['file', 'stamp_ns', 'x', 'y', 'z', 'qx', 'qy', 'qz', 'qw'])
                for i in idx:
                    T = seq.poses[i]
                    w.writerow([str(seq.files[i].resolve()), int(seq.stamps_ns[i]),
                                *(f'{v:.9g}' for v in T[:3, 3]),
                                *(f'{v:.12g}' for v in matrix_to_quat(T[:3, :3]))])
        if (world / 'folders').is_dir():
            (world / 'world.json').write_text(json.dumps(
                {'source': str(Path(path).resolve()), 'split': split}) + '\n')
            worlds.append(str(world))
        log.info('%s %s split: %d sequences, %d submaps', env, split, len(items),
                 sum(len(i) for _, i in items))
    return worlds
