"""Generate `mixed` training worlds with dense, randomised aerial (ALS) tiles for cross-source
training of the polar descriptor (ground submaps against aerial tiles).

Every world: 2 ground sessions x 50 submaps (as bench/make_training_data.py) plus nadir ALS
tiles of the database-session world every ``--spacing`` metres (default 20 m, denser than the
benchmarks' 45-50 m, so tile-to-submap offsets of 0-30 m are all seen). The ALS sensor is drawn
per world from the seed: pulse density 1.5-10 /m^2, 1-4 returns, scan angle 10-30 deg, voxel
0.3-0.6 m. Validation worlds (``--val-seeds``, into val/) keep the `mixed` preset's own ALS
tiles (every 50 m, as the cross-source benchmarks). Worlds already written (world.json
present) are kept.

    .venv/bin/python bench/make_aerial_training_data.py data/aerial --seeds 1000-1059 \
        --val-seeds 4100-4103
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))


def aerial_preset(seed: int, spacing_m: float):
    """The `mixed` preset of ``seed`` with a randomised ALS sensor and tile spacing."""
    import numpy as np

    from hotfloc_core.sim.presets import get_preset

    p = get_preset('mixed', seed)
    rng = np.random.default_rng([seed, 7001])
    spec = dataclasses.replace(
        p.aerial, tile_spacing_m=float(spacing_m), tile_m=70.0,
        pulses_per_m2=float(np.exp(rng.uniform(np.log(1.5), np.log(10.0)))),
        max_returns=int(rng.integers(1, 5)),
        max_scan_angle_deg=float(rng.uniform(10.0, 30.0)),
        voxel_m=float(rng.uniform(0.3, 0.6)))
    return dataclasses.replace(p, aerial=spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('out', help='output folder (train/mixed_<seed>)')
    ap.add_argument('--seeds', default='1000-1059')
    ap.add_argument('--val-seeds', default='4100-4103',
                    help="validation worlds with the preset's own ALS tiles")
    ap.add_argument('--spacing', type=float, default=20.0, help='ALS tile spacing, metres')
    ap.add_argument('--submaps', type=int, default=50, help='ground submaps per session')
    args = ap.parse_args(argv)

    from tqdm import tqdm

    from hotfloc_core.sim.generate import generate
    from hotfloc_core.train.worlds import seed_range

    logging.basicConfig(format='%(message)s', level=logging.WARNING)
    jobs = [('train', s) for s in seed_range(args.seeds)] + \
        [('val', s) for s in seed_range(args.val_seeds)]
    for split, seed in tqdm(jobs, desc='aerial worlds', unit='world'):
        folder = Path(args.out) / split / f'mixed_{seed}'
        if (folder / 'world.json').is_file():
            continue
        t0 = time.perf_counter()
        preset = aerial_preset(seed, args.spacing) if split == 'train' else 'mixed'
        generate(folder, preset, seed, num_sessions=2, num_submaps=args.submaps,
                 write_bags=False, aerial=True, summary=False)
        tqdm.write(f'{folder}: {time.perf_counter() - t0:.1f} s, '
                   f"{len(list((folder / 'aerial' / 'submaps').glob('*.npy')))} tiles")
    return 0


if __name__ == '__main__':
    sys.exit(main())
