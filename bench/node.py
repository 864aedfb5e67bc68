"""Localiser node under load: publish submaps at 20 Hz for 60 s over DDS, print the output rate,
end-to-end latency (publish -> ~/pose) p50/p95, drop count and node RSS growth.

    .venv/bin/python bench/node.py                 # 20 Hz, 60 s, tiny simulated map
    .venv/bin/python bench/node.py --duration 10   # shorter
    hotfloc bench node --map MAP --weights W --queries BAG_OR_FOLDER
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _node_common import add_load_arguments, run_load, write_json  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_load_arguments(p, duration_s=60.0)
    args = p.parse_args(argv)
    report = run_load(args, 'bench_node')
    print(report.text())
    write_json(report, args.json, {'bench': 'node', 'reranker': args.reranker})
    return 0 if report.node_alive else 1


if __name__ == '__main__':
    sys.exit(main())
