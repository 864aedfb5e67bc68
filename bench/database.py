"""Map database benchmark: build, open, search (k=20), levels() and RSS at 1k/10k/100k entries.

Synthetic entries (random unit descriptors, random local features at the cpu-small dims) are
written with MapDatabaseWriter; each map is then opened in a fresh subprocess so the RSS
increase is that of opening and querying alone. Prints a Markdown table (docs/database.md).

    .venv/bin/python bench/database.py [--sizes 1000,10000,100000] [--points 64,32,8]

``--verify`` measures the integrity checks instead: hashlib sha256 throughput, and per map the
cheap open, open with ``verify=True`` (every whole-file sha256), and the worst-case location of
damaged entries (every per-entry checksum recomputed, as when every file is damaged), each in a
fresh process (the map files are in the page cache: just written).

    .venv/bin/python bench/database.py --verify --sizes 1000,10000 [--points 4096,1024,256]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

LEVEL_DIMS = [64, 128, 64]
DESC_DIM = 256


def build(path: Path, n: int, points: list[int], seed: int = 0) -> dict:
    import torch
    from tqdm import tqdm

    from hotfloc_core.database_writer import MapDatabaseWriter
    from hotfloc_core.types import LevelFeatures

    rng = np.random.default_rng(seed)
    # A pool of level sets reused across entries keeps generation cheap; descriptors are unique.
    pool = []
    for _ in range(16):
        lv = []
        for s, (k, d) in enumerate(zip(points, LEVEL_DIMS)):
            parent = rng.integers(0, points[s + 1], k) if s + 1 < len(points) else np.full(k, -1)
            lv.append(LevelFeatures(torch.from_numpy(rng.normal(size=(k, 3)).astype(np.float32)),
                                    torch.from_numpy(rng.normal(size=(k, d)).astype(np.float32)),
                                    torch.from_numpy(parent), torch.zeros(k, dtype=torch.long)))
        pool.append(lv)
    import psutil

    rss0 = psutil.Process().memory_info().rss
    t0 = time.perf_counter()
    with MapDatabaseWriter(path, 'bench', LEVEL_DIMS, f'synthetic {n}', overwrite=True) as w:
        for i in tqdm(range(n), desc=f'write {n}', unit='entry', leave=False, mininterval=5):
            d = rng.normal(size=DESC_DIM).astype(np.float32)
            T = np.eye(4)
            T[:3, 3] = rng.uniform(-1000, 1000, 3)
            w.add(pool[i % len(pool)], d / np.linalg.norm(d), T, i)
    seconds = time.perf_counter() - t0
    build_rss = (psutil.Process().memory_info().rss - rss0) / 2 ** 20
    size = sum(f.stat().st_size for f in path.iterdir())
    return {'build_s': seconds, 'entries_per_s': n / seconds, 'size_mb': size / 2 ** 20,
            'build_rss_mb': build_rss}


def measure(path: Path, index: str, queries: int = 200) -> dict:
    """Run in a fresh process: open, search, levels; RSS increase over the bare interpreter."""
    import faiss  # noqa: F401
    import psutil
    import torch  # noqa: F401  (imported before the baseline so torch is not counted)

    from hotfloc_core.database import MapDatabase

    torch.set_num_threads(1)
    proc = psutil.Process()
    rss0 = proc.memory_info().rss
    t0 = time.perf_counter()
    db = MapDatabase.open(path, index=index, ivf_threshold=50_000)
    open_s = time.perf_counter() - t0
    rng = np.random.default_rng(1)
    picks = rng.integers(0, len(db), queries)
    desc = np.array(db.global_descriptors[picks])
    noisy = desc + rng.normal(0, 0.02, desc.shape).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    times, hits = [], 0
    for q, truth in zip(noisy, picks):
        t = time.perf_counter()
        idx, _ = db.search(q, 20)
        times.append(time.perf_counter() - t)
        hits += int(idx[0] == truth)
    lv_times = []
    for i in picks[:100]:
        t = time.perf_counter()
        db.levels(int(i))
        lv_times.append(time.perf_counter() - t)
    rss1 = proc.memory_info().rss
    t = time.perf_counter()
    db.verify()
    verify_s = time.perf_counter() - t
    return {'open_s': open_s, 'search_ms_mean': 1e3 * float(np.mean(times)),
            'search_ms_p50': 1e3 * float(np.median(times)),
            'search_ms_p95': 1e3 * float(np.percentile(times, 95)),
            'levels_ms_mean': 1e3 * float(np.mean(lv_times)), 'recall_at_1': hits / queries,
            'rss_increase_mb': (rss1 - rss0) / 2 ** 20, 'verify_s': verify_s,
            'index': db.index_kind}


def sha256_throughput(mb: int = 256) -> float:
    """hashlib sha256 over an in-memory buffer, MB/s (best of 3)."""
    import hashlib

    buf = np.random.default_rng(0).integers(0, 256, mb << 20, dtype=np.uint8).tobytes()
    best = float('inf')
    for _ in range(3):
        t = time.perf_counter()
        hashlib.sha256(buf).digest()
        best = min(best, time.perf_counter() - t)
    return mb / best


def measure_verify(path: Path) -> dict:
    """Run in a fresh process: cheap open, open(verify=True), locate every entry's sums."""
    import faiss  # noqa: F401
    import torch  # noqa: F401

    from hotfloc_core.database import MapDatabase
    from hotfloc_core.database_format import entry_row_ranges, entry_sums_of, level_of

    t = time.perf_counter()
    MapDatabase.open(path)
    open_s = time.perf_counter() - t
    t = time.perf_counter()
    db = MapDatabase.open(path, verify=True)
    open_verify_s = time.perf_counter() - t
    t = time.perf_counter()
    for name in db.manifest['entry_sums']['columns']:
        s = level_of(name)
        off = None if s is None else db.array(f'level{s}_offsets')
        entry_sums_of(db.array(name), entry_row_ranges(name, len(db), off))
    locate_s = time.perf_counter() - t
    return {'open_s': open_s, 'open_verify_s': open_verify_s, 'locate_all_s': locate_s}


def main_verify(args, points: list[int], root: Path, env: dict) -> int:
    rate = sha256_throughput()
    rows = []
    for n in [int(s) for s in args.sizes.split(',')]:
        path = root / f'map_{n}'
        row = {'entries': n, **build(path, n, points)}
        out = subprocess.run([sys.executable, __file__, '--measure-verify', str(path)],
                             check=True, capture_output=True, text=True, env=env)
        rows.append({**row, **json.loads(out.stdout.strip().splitlines()[-1])})
        shutil.rmtree(path)
    print(f'sha256 (hashlib, 256 MB in memory): {rate:.0f} MB/s; points per level per entry '
          f'{points}, dims {LEVEL_DIMS}, descriptor {DESC_DIM}')
    print('| entries | size MB | kB per entry | open s | open + verify s | verify MB/s | '
          'locate every entry s |')
    print('|---|---|---|---|---|---|---|')
    for r in rows:
        v = r['open_verify_s'] - r['open_s']
        print(f"| {r['entries']} | {r['size_mb']:.0f} | {1024 * r['size_mb'] / r['entries']:.0f}"
              f" | {r['open_s']:.3f} | {r['open_verify_s']:.3f} | "
              f"{r['size_mb'] / max(v, 1e-9):.0f} | {r['locate_all_s']:.2f} |")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sizes', default='1000,10000,100000')
    ap.add_argument('--points', default='64,32,8', help='octants per level per entry')
    ap.add_argument('--dir', default=None, help='where to write the maps (default: a temp dir)')
    ap.add_argument('--verify', action='store_true',
                    help='measure sha256 throughput and the open + verify times instead')
    ap.add_argument('--measure', nargs=2, metavar=('MAP', 'INDEX'), help=argparse.SUPPRESS)
    ap.add_argument('--measure-verify', metavar='MAP', help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        print(json.dumps(measure(Path(args.measure[0]), args.measure[1])))
        return 0
    if args.measure_verify:
        print(json.dumps(measure_verify(Path(args.measure_verify))))
        return 0
    points = [int(p) for p in args.points.split(',')]
    root = Path(args.dir or tempfile.mkdtemp(prefix='hotfloc-bench-db-'))
    env = {**os.environ, 'OMP_NUM_THREADS': os.environ.get('OMP_NUM_THREADS', '1')}
    if args.verify:
        try:
            return main_verify(args, points, root, env)
        finally:
            if not args.dir:
                shutil.rmtree(root, ignore_errors=True)
    rows = []
    try:
        for n in [int(s) for s in args.sizes.split(',')]:
            path = root / f'map_{n}'
            row = {'entries': n, **build(path, n, points)}
            indexes = ['flat', 'ivf'] if n >= 50_000 else ['flat']
            for index in indexes:
                out = subprocess.run([sys.executable, __file__, '--measure', str(path), index],
                                     check=True, capture_output=True, text=True, env=env)
                rows.append({**row, **json.loads(out.stdout.strip().splitlines()[-1])})
            shutil.rmtree(path)
    finally:
        if not args.dir:
            shutil.rmtree(root, ignore_errors=True)
    print(f'points per level per entry {points}, dims {LEVEL_DIMS}, descriptor {DESC_DIM}, '
          f'OMP_NUM_THREADS={env["OMP_NUM_THREADS"]}')
    print('| entries | index | size MB | build s | build RSS MB | open s | '
          'search ms p50 / mean / p95, k=20 | recall@1 | levels() ms | RSS increase MB | '
          'verify s |')
    print('|---|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        print(f"| {r['entries']} | {r['index']} | {r['size_mb']:.0f} | {r['build_s']:.1f} | "
              f"{r['build_rss_mb']:.0f} | {r['open_s']:.3f} | "
              f"{r['search_ms_p50']:.2f} / {r['search_ms_mean']:.2f} / "
              f"{r['search_ms_p95']:.2f} | "
              f"{r['recall_at_1']:.3f} | {r['levels_ms_mean']:.3f} | "
              f"{r['rss_increase_mb']:.0f} | {r['verify_s']:.2f} |")
    return 0


if __name__ == '__main__':
    sys.exit(main())
