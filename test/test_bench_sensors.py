"""bench/sensors.py on a tiny world: three gate settings per (preset, sensor) row, all through
the public CLI, rates that add up, and reuse of what is already in --out."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
WEIGHTS = REPO / 'weights' / 'cpu-small.safetensors'


@pytest.mark.skipif(not WEIGHTS.is_file(), reason='shipped weights missing')
def test_sensor_sweep_reports_each_gate_setting_and_resumes(tmp_path):
    cmd = [sys.executable, str(REPO / 'bench' / 'sensors.py'), '--out', str(tmp_path / 'out'),
           '--pairs', 'tiny:vlp16', '--submaps', '6', '--seed', '2',
           '--json', str(tmp_path / 's.json')]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    rows = [ln for ln in proc.stdout.splitlines() if ln.startswith('| tiny | vlp16 |')]
    assert len(rows) == 1
    for cell in rows[0].split('|')[3:6]:          # localised / wrong / silent, each setting
        assert sum(int(v) for v in cell.split('/')) in (99, 100, 101)
    report = json.loads((tmp_path / 's.json').read_text())['tiny:vlp16']
    assert set(report) == {'odometry', 'no odometry', 'speed bound'}
    world = tmp_path / 'out' / 'tiny_vlp16_2'
    assert (world / 'map' / 'manifest.json').is_file()
    assert 'max_speed_mps: 5.0' in (world / 'speed_bound.yaml').read_text()
    stamp = (world / 'result_odometry.json').stat().st_mtime_ns
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and rows[0] in again.stdout
    assert (world / 'result_odometry.json').stat().st_mtime_ns == stamp     # reused
