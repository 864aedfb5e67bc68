"""Each module imports only downwards: no two modules of hotfloc_core / hotfloc_ros import each
other (lazy imports inside functions count too; a package and its own modules are exempt)."""

from __future__ import annotations

import ast
import itertools
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def module_imports() -> dict[str, set[str]]:
    mods: dict[str, set[str]] = {}
    for pkg in ('hotfloc_core', 'hotfloc_ros'):
        for f in sorted((REPO / pkg).rglob('*.py')):
            name = '.'.join(f.relative_to(REPO).with_suffix('').parts)
            name = name.removesuffix('.__init__')
            deps: set[str] = set()
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module:
                    deps.add(node.module)
                    deps.update(f'{node.module}.{a.name}' for a in node.names)
                elif isinstance(node, ast.Import):
                    deps.update(a.name for a in node.names)
            mods[name] = deps
    return mods


def test_no_two_module_import_circles():
    mods = module_imports()
    assert len(mods) > 50
    circles = [(a, b) for a, b in itertools.combinations(sorted(mods), 2)
               if b in mods[a] and a in mods[b]
               and not (a.startswith(b + '.') or b.startswith(a + '.'))]
    assert circles == []


def test_the_checker_reads_top_level_and_lazy_imports():
    """Not vacuous: a top-level and a function-level import of the node are both seen."""
    node = module_imports()['hotfloc_ros.localiser_node']
    assert 'hotfloc_ros.qos' in node              # top level
    assert 'hotfloc_ros.scan_input' in node       # inside a method
