"""`hotfloc` umbrella command. Each subcommand lives in hotfloc_ros/commands/<name>.py with
``add_arguments(parser)`` and ``run(args) -> int``; heavy imports happen inside ``run`` so
``--help`` is instant. Core errors become one clear line on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from hotfloc_core import __version__
from hotfloc_core.errors import HotflocError

SUBCOMMANDS = {
    'simulate': 'Simulate forest / urban LiDAR sessions (bags + training folders)',
    'build-map': 'Build a map database from a prior session (bag or folder)',
    'evaluate': 'Replay queries against a map and print paper-style metrics',
    'train': 'Train the network (two stages) from a YAML config',
    'bench': 'Run a benchmark script from bench/',
    'info': 'Summarise (and verify) a map database, or dump the default config',
    'demo': 'Simulate, build a map, evaluate: the `make demo` job',
    'reproduce': "The paper's Wild-Places / CS-Wild-Places tables from the datasets",
}


def _module(name: str):
    return importlib.import_module(f'hotfloc_ros.commands.{name.replace("-", "_")}')


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='hotfloc',
        description='HOTFLoc++ global LiDAR localisation: simulate, build maps, evaluate.')
    parser.add_argument('--version', action='version', version=f'hotfloc {__version__}')
    parser.add_argument('-v', '--verbose', action='store_true', help='debug logging')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name, help_text in SUBCOMMANDS.items():
        try:
            mod = _module(name)
        except ModuleNotFoundError as exc:
            if exc.name != f'hotfloc_ros.commands.{name.replace("-", "_")}':
                raise
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format='%(levelname)s %(name)s: %(message)s')
    if not getattr(args, '_run', None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except HotflocError as exc:
        print(f'hotfloc {args.command}: error: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f'hotfloc {args.command}: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
