"""`hotfloc info MAP [--verify]` summarises a map database; `--dump-config` prints the config."""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('map', nargs='?', default=None, help='map database directory')
    p.add_argument('--verify', action='store_true',
                   help='check the sha256 of every array (reads every byte)')
    p.add_argument('--weights', default=None,
                   help='also check that the map was built with these weights')
    p.add_argument('--json', action='store_true', help='print the summary as JSON')
    p.add_argument('--dump-config', action='store_true',
                   help='print the default configuration (commented YAML) and exit')


def _human(n: float) -> str:
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if n < 1024 or unit == 'GiB':
            return f'{n:.1f} {unit}' if unit != 'B' else f'{int(n)} B'
        n /= 1024
    return str(n)


def run(args: argparse.Namespace) -> int:
    from hotfloc_core.config import HotflocConfig, dump_commented
    from hotfloc_core.database import MapDatabase
    from hotfloc_core.errors import InputError

    if args.dump_config:
        sys.stdout.write(dump_commented(HotflocConfig()))
        return 0
    if not args.map:
        raise InputError('give a MAP directory (or --dump-config)')
    expected = None
    if args.weights:
        from hotfloc_core.model.network import load_network

        expected = load_network(args.weights, 'cpu').fingerprint()
    with MapDatabase.open(args.map, expected_fingerprint=expected, verify=args.verify) as db:
        s = db.summary()
    s['verified'] = bool(args.verify)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    lines = [f'map          {s["path"]}', f'entries      {s["entries"]}',
             f'model        {s["fingerprint"]}', f'created      {s["created"]}',
             f'size         {_human(s["size_bytes"])}',
             f'descriptor   {s["descriptor_dim"]}-d', f'levels dims  {s["level_dims"]}',
             f'level points {s["level_points"]}', 'source       ' + '\n             '.join(
                 str(x) for x in s['source']),
             f'checksums    {"verified" if args.verify else "not checked (use --verify)"}']
    print('\n'.join(lines))
    return 0
