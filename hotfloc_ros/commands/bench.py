"""`hotfloc bench NAME [ARGS...]`: run the benchmark script bench/NAME.py with ARGS."""

from __future__ import annotations

import argparse
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parents[2] / 'bench'


def available() -> list[str]:
    return sorted(p.stem for p in BENCH_DIR.glob('*.py') if not p.stem.startswith('_'))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument('name', help='benchmark in bench/ (e.g. pipeline, database, rerank)')
    p.add_argument('args', nargs=argparse.REMAINDER, help='arguments passed to the script')


def run(args: argparse.Namespace) -> int:
    import runpy
    import sys

    from hotfloc_core.errors import InputError

    script = BENCH_DIR / f'{args.name}.py'
    if not script.is_file():
        raise InputError(f"no benchmark '{args.name}' in {BENCH_DIR}; available: "
                         f"{', '.join(available()) or 'none'}")
    saved = sys.argv
    sys.argv = [str(script), *args.args]
    try:
        runpy.run_path(str(script), run_name='__main__')
    except SystemExit as exc:
        return int(exc.code or 0) if not isinstance(exc.code, str) else 1
    finally:
        sys.argv = saved
    return 0
