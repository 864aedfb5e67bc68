"""Short CI form of the node soak (bench/soak.py, issue 11): load through a live node."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from ros_harness import ros_env, unique_domain_id

pytestmark = pytest.mark.ros
REPO = Path(__file__).resolve().parent.parent


def test_soak_short_form_passes_and_reports_figures(tmp_path):
    out = tmp_path / 'soak.json'
    proc = subprocess.run(
        [sys.executable, str(REPO / 'bench' / 'soak.py'), '--short', '--duration', '10',
         '--reranker', 'none', '--max-points', '1500', '--json', str(out)],
        env=ros_env(unique_domain_id()), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report['failures'] == [] and report['node_alive']
    assert report['published'] >= 150  # 20 Hz for 10 s (minus scheduling slack)
    assert report['processed'] >= 1 and report['errors'] == 0
    # Latest-only: every received submap is processed, dropped as stale, or still in flight.
    assert report['received'] <= report['published'] + 1
    assert report['processed'] + report['dropped_stale'] >= report['received'] - 2
    assert report['latency_report_ms']['p50'] > 0
    assert 'soak: PASS' in proc.stdout
