"""bench/_speed_probe.py: the fixed workload printed beside benchmark timings."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / 'bench'))

from _speed_probe import REFERENCE_MS, load_and_probe_text, probe, probe_text  # noqa: E402


def test_probe_text_reports_both_times_as_ratios_to_the_reference():
    text = probe_text((2 * REFERENCE_MS[0], REFERENCE_MS[1] / 2))
    assert f'matmul {2 * REFERENCE_MS[0]:.0f} ms (x2.00)' in text
    assert f'KD-tree {REFERENCE_MS[1] / 2:.0f} ms (x0.50)' in text


def test_probe_times_are_positive_and_leave_the_thread_setting_alone():
    import torch

    before = torch.get_num_threads()
    mm, kd = probe()
    assert mm > 0 and kd > 0 and torch.get_num_threads() == before


def test_the_benches_line_gives_the_load_then_the_probe():
    line = load_and_probe_text()
    assert line.startswith('load average ') and '; speed probe: matmul ' in line
