"""`hotfloc info MAP [--verify]` summarises a map database; `--dump-config` prints the config.

With ``--verify`` every checksum is checked; damaged files are listed with their damaged
entries (per-entry checksums) and the exit status is 1.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('map', nargs='?', default=None, help='map database directory')
    p.add_argument('--verify', action='store_true',
                   help='check every checksum (reads every byte) and list the damaged '
                        'entries per file; exit 1 when any')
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
    if args.verify:
        db = MapDatabase.inspect(args.map, expected_fingerprint=expected)
    else:
        db = MapDatabase.open(args.map, expected_fingerprint=expected)
    with db:
        s = db.summary()
        damage = db.damage
    s['verified'] = bool(args.verify)
    if damage is not None:
        s['damaged'] = {f: (None if e is None else list(e)) for f, e in damage.files.items()}
        s['damaged_entries'] = sorted(damage.entries)
    if args.json:
        print(json.dumps(s, indent=2))
        return _fail_if_damaged(db.path, damage)
    lines = [f'map          {s["path"]}', f'entries      {s["entries"]}',
             f'model        {s["fingerprint"]}', f'created      {s["created"]}',
             f'size         {_human(s["size_bytes"])}',
             f'descriptor   {s["descriptor_dim"]}-d', f'levels dims  {s["level_dims"]}',
             f'level points {s["level_points"]}', 'source       ' + '\n             '.join(
                 str(x) for x in s['source']),
             'entries are  ' + ('aerial tiles (axis-aligned with the map): ground queries are '
                                're-ranked by terrain' if s['aerial_tiles'] else
                                'ground submaps'),
             f'checksums    {_checksums_line(damage)}']
    if not s['entry_checksums']:
        lines.append('             whole-file only (built before per-entry checksums; '
                     'rebuild to name damaged entries)')
    if damage is not None and not damage.ok:
        for f, e in damage.files.items():
            where = 'entries ' + ' '.join(map(str, e)) if e else 'not located to entries'
            lines.append(f'  damaged    {f}: {where}')
        lines.append(f'  {len(damage.entries)} of {s["entries"]} entries damaged; '
                     + ('rebuild the map, or use it without them (--skip-damaged, '
                        'node skip_damaged_entries:=true)' if damage.located else
                        f'{damage.reason or "damage not located to entries"}; rebuild the map'))
    print('\n'.join(lines))
    return _fail_if_damaged(db.path, damage)


def _fail_if_damaged(path, damage) -> int:
    """0 for an intact (or unchecked) map; else the one-line MapDatabaseError (exit 1)."""
    from hotfloc_core.database import damage_error

    if damage is None or damage.ok:
        return 0
    raise damage_error(path, damage)


def _checksums_line(damage) -> str:
    if damage is None:
        return 'not checked (use --verify)'
    if damage.ok:
        return 'verified'
    return 'DAMAGED: ' + damage.describe()
