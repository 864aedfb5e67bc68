"""Shared pytest fixtures."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory) -> Path:
    """Build the package with colcon into a temp workspace once; return the install prefix.

    The node executable is ``<prefix>/hotfloc_ros/lib/hotfloc_ros/localiser``, exactly what
    ``ros2 run hotfloc_ros localiser`` would start.
    """
    ws = tmp_path_factory.mktemp('colcon_ws')
    colcon = shutil.which('colcon', path=str(VENV_BIN)) or shutil.which('colcon')
    assert colcon, 'colcon is not installed (colcon-core is in requirements.txt)'
    env = dict(os.environ, PATH=f'{VENV_BIN}{os.pathsep}{os.environ.get("PATH", "")}')
    proc = subprocess.run(
        [colcon, 'build', '--base-paths', str(REPO), '--build-base', str(ws / 'build'),
         '--install-base', str(ws / 'install'), '--event-handlers', 'console_direct-'],
        cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout}\n{proc.stderr}'
    log = (ws / 'log' / 'latest_build' / 'logger_all.log')
    if log.exists():
        assert 'Failed to parse potential ROS package manifest' not in log.read_text(), \
            'package.xml failed catkin_pkg validation; colcon fell back to a plain build'
    return ws / 'install'


def installed_env(prefix: Path, extra: dict | None = None) -> dict:
    """Environment equivalent to sourcing ``<prefix>/setup.sh`` for the hotfloc_ros package."""
    pkg = prefix / 'hotfloc_ros'
    site = sorted(pkg.glob('lib/python3*/site-packages'))
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = os.pathsep.join(
        [str(pkg)] + ([env['AMENT_PREFIX_PATH']] if env.get('AMENT_PREFIX_PATH') else []))
    env['PYTHONPATH'] = os.pathsep.join(
        [str(s) for s in site] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    env['PATH'] = f'{VENV_BIN}{os.pathsep}{env.get("PATH", "")}'
    if extra:
        env.update(extra)
    return env
