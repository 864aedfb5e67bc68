"""ROS parameters generated from the config tree: names, validation, read-only, localiser.yaml."""

from __future__ import annotations

import array
from pathlib import Path

import pytest
import yaml

from hotfloc_core.config import HotflocConfig
from hotfloc_core.config_base import flatten
from hotfloc_core.errors import ConfigError
from hotfloc_ros.params import (
    NOT_NODE_PARAMETERS,
    apply_changes,
    config_from_values,
    localiser_yaml_text,
    parameter_specs,
    plain_value,
    ros_name,
)

REPO = Path(__file__).resolve().parent.parent


def test_every_node_leaf_is_a_parameter_with_unique_name():
    specs = parameter_specs()
    names = [s.name for s in specs]
    assert len(names) == len(set(names))
    dotted = {s.dotted for s in specs}
    for leaf in flatten(HotflocConfig()):
        excluded = any(leaf.startswith(p) for p in NOT_NODE_PARAMETERS)
        assert (leaf in dotted) != excluded, leaf
    assert {'map_path', 'weights', 'cloud_topic', 'map_frame', 'reliability',
            'publish_rate_limit', 'input_mode', 'reranker', 'retrieval.top_k',
            'runtime.device', 'accept.min_inliers'} <= set(names)
    assert ros_name('node.map_path') == 'map_path'
    by = {s.name: s for s in specs}
    assert by['runtime.device'].read_only and by['model.backbone.channels'].read_only
    assert not by['accept.min_inliers'].read_only and not by['map_path'].read_only
    assert 'unit m' in by['preprocess.voxel_size_m'].description


def test_defaults_round_trip_through_values():
    specs = parameter_specs()
    cfg = config_from_values({s.name: s.default for s in specs}, specs)
    assert cfg == HotflocConfig()


def test_apply_changes_validates_like_the_core():
    specs = parameter_specs()
    cfg, changed = apply_changes(HotflocConfig(), {'accept.min_inliers': 30,
                                                   'preprocess.voxel_size_m': 1,
                                                   'use_sim_time': True}, specs)
    assert cfg.accept.min_inliers == 30 and cfg.preprocess.voxel_size_m == 1.0
    assert isinstance(cfg.preprocess.voxel_size_m, float)
    assert changed == ['accept.min_inliers', 'preprocess.voxel_size_m']
    with pytest.raises(ConfigError, match=r'accept\.min_inlier_ratio.*maximum'):
        apply_changes(cfg, {'accept.min_inlier_ratio': 2.0}, specs)
    with pytest.raises(ConfigError, match=r'reranker.*not one of'):
        apply_changes(cfg, {'reranker': 'best'}, specs)
    with pytest.raises(ConfigError, match='read-only'):
        apply_changes(cfg, {'weights': '/tmp/x.safetensors'}, specs)
    with pytest.raises(ConfigError, match='expected an integer'):
        apply_changes(cfg, {'retrieval.top_k': 2.5}, specs)


def test_array_values_become_lists():
    assert plain_value(array.array('q', [1, 2])) == [1, 2]
    specs = parameter_specs()
    with pytest.raises(ConfigError, match='read-only'):
        apply_changes(HotflocConfig(), {'model.backbone.channels': array.array('q', [8])}, specs)
    cfg = config_from_values({'model.backbone.channels': array.array('q', [64, 128, 64])}, specs)
    assert cfg.model.backbone.channels == [64, 128, 64]


def test_shipped_localiser_yaml_is_generated_and_valid():
    text = (REPO / 'config' / 'localiser.yaml').read_text()
    assert text == localiser_yaml_text(), 'regenerate config/localiser.yaml (params.py)'
    params = yaml.safe_load(text)['/**']['ros__parameters']
    params.pop('use_sim_time')
    specs = parameter_specs()
    assert set(params) <= {s.name for s in specs}
    assert config_from_values(params, specs) == HotflocConfig()
    assert params['reliability'] == 'auto'  # best effort + reliable subscriptions by default
