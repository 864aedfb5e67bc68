"""bench/policy.py on a tiny simulated world: the policy filter, --head, and coherent rates."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from hotfloc_core.sim import generate

REPO = Path(__file__).resolve().parent.parent
WEIGHTS = REPO / 'weights' / 'cpu-small.safetensors'


@pytest.mark.skipif(not WEIGHTS.is_file(), reason='shipped weights missing')
def test_policy_bench_runs_the_chosen_policies_and_their_rates_add_up(tmp_path):
    world = tmp_path / 'tiny_3'
    generate(world, 'tiny', 3, num_sessions=2, num_submaps=6, write_bags=False, aerial=False,
             summary=False)
    out = tmp_path / 'policy.json'
    proc = subprocess.run(
        [sys.executable, str(REPO / 'bench' / 'policy.py'), str(WEIGHTS), str(world),
         '--cache', str(tmp_path / 'cache'), '--limit', '3', '--radius', '6',
         '--policies', 'top 1|(default)', '--head', 'num_correspondences=128',
         '--json', str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report['head'] == ['num_correspondences=128']
    assert sorted(report['policies']) == ['adaptive, up to 5 (default)', 'top 1']
    for name, m in report['policies'].items():
        assert m['localised'] + m['wrong'] + m['silent'] == pytest.approx(1.0), name
        assert m['localised'] <= m['sr_all'] + 1e-9       # published-and-right is settled-right
        # ICP runs: at most the head's start and the polar yaw start per registration
        assert 2 * m['registrations_mean'] >= m['refinements_mean'] >= 0
    assert report['policies']['top 1']['registrations_mean'] <= 1.0
    assert 'head settings' in proc.stdout


def test_policy_bench_refuses_a_filter_that_names_no_policy(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(REPO / 'bench' / 'policy.py'), str(WEIGHTS), str(tmp_path),
         '--policies', 'nosuch'], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and 'names none of' in proc.stderr


def test_bench_overrides_type_their_values_and_name_what_is_wrong():
    """``--head`` / ``--set`` values take the setting's type; 'false' is False (bool('false')
    is True); unknown names stop the bench with the name."""
    sys.path.insert(0, str(REPO / 'bench'))
    from _head_settings import apply_config_settings, apply_head_settings

    from hotfloc_core.config import HotflocConfig
    from hotfloc_core.model.registration import RegistrationHead

    cfg = HotflocConfig()
    apply_config_settings(cfg, ['refine.hypotheses=0', 'node.pipelined=true',
                                'accept.min_inlier_ratio=0.5'])
    assert cfg.refine.hypotheses == 0 and cfg.node.pipelined is True
    assert cfg.accept.min_inlier_ratio == 0.5
    head = RegistrationHead([8, 8, 8])
    apply_head_settings(head, ['ground_levelling=false', 'sinkhorn_iterations=7'])
    assert head.ground_levelling is False and head.optimal_transport.iterations == 7
    with pytest.raises(SystemExit, match='nosuch'):
        apply_config_settings(cfg, ['nosuch.key=1'])
    with pytest.raises(SystemExit, match='true or false'):
        apply_head_settings(head, ['ground_levelling=maybe'])
    with pytest.raises(SystemExit, match='bogus'):
        apply_head_settings(head, ['bogus=1'])
