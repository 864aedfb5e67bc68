"""hotfloc_core must never import ROS: checked statically and at import time."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parent.parent / 'hotfloc_core'
ROS_MODULES = ('rclpy', 'sensor_msgs', 'geometry_msgs', 'nav_msgs', 'std_msgs', 'std_srvs',
               'diagnostic_msgs', 'visualization_msgs', 'builtin_interfaces', 'rosidl_runtime_py',
               'hotfloc_ros')


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name.split('.')[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split('.')[0])
    return names


def test_no_ros_import_statically():
    files = sorted(CORE.rglob('*.py'))
    assert len(files) > 5
    offenders = {str(f.relative_to(CORE)): sorted(_imported_modules(f) & set(ROS_MODULES))
                 for f in files}
    assert {k: v for k, v in offenders.items() if v} == {}


def test_no_ros_module_loaded_by_core_import():
    mods = [f'hotfloc_core.{p.stem}' for p in CORE.glob('*.py') if p.stem != '__init__']
    code = ('import importlib, sys\n'
            f'for m in {mods!r}:\n    importlib.import_module(m)\n'
            f'print(sorted(m for m in sys.modules if m.split(".")[0] in {ROS_MODULES!r}))')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == '[]'
