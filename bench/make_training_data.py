"""Generate the synthetic training / validation worlds used for weights/cpu-small.safetensors.

Training: randomised forests (`mixed` preset family, every world's structure, species, sensor
and change rates drawn from its seed). Validation: other `mixed` seeds. The named presets
(eucalypt_dense, pine_plantation, open_woodland, urban) are never used, so any evaluation on them
is on held-out worlds.

    .venv/bin/python bench/make_training_data.py data/train            # the shipped recipe
    .venv/bin/python bench/make_training_data.py data/train --train-seeds 1000-1003 --submaps 20
    .venv/bin/python bench/make_training_data.py data/fusion --train-seeds 3000-3011 \
        --val-seeds ''      # held-out worlds for the MSGV polar fusion fit
    .venv/bin/python bench/make_training_data.py data/varied --preset varied   # later sessions
        # may carry another LiDAR and accumulation window (config/train_polar_varied.yaml)
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

TRAIN_SEEDS = '1000-1219'
VAL_SEEDS = '2000-2003'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('out', help='output folder (train/mixed_<seed>, val/mixed_<seed>)')
    ap.add_argument('--train-seeds', default=TRAIN_SEEDS)
    ap.add_argument('--val-seeds', default=VAL_SEEDS)
    ap.add_argument('--sessions', type=int, default=2)
    ap.add_argument('--submaps', type=int, default=50, help='submaps per session')
    ap.add_argument('--preset', default='mixed', choices=('mixed', 'varied'),
                    help='world family (varied: mixed worlds whose later sessions may carry '
                         'another LiDAR)')
    args = ap.parse_args(argv)

    from hotfloc_core.train.worlds import WorldJob, seed_range, write_worlds

    logging.basicConfig(format='%(message)s')
    logging.getLogger('hotfloc_core.train.worlds').setLevel(logging.INFO)   # a line per world
    out = Path(args.out)
    write_worlds([WorldJob(out / split / f'{args.preset}_{seed}', args.preset, seed)
                  for split, seeds in (('train', args.train_seeds), ('val', args.val_seeds))
                  for seed in seed_range(seeds)], args.sessions, args.submaps)
    (out / 'MANIFEST.json').write_text(json.dumps({
        'train_seeds': seed_range(args.train_seeds), 'val_seeds': seed_range(args.val_seeds),
        'sessions': args.sessions, 'submaps_per_session': args.submaps,
        'preset': args.preset},
        indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
