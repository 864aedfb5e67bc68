"""The typed config tree: strict keys at any depth, ranges with units, round-trip of defaults."""

from __future__ import annotations

import pytest
import yaml

from hotfloc_core.config import (
    DEFAULT_CONFIG_PATH,
    HotflocConfig,
    dump_commented,
    dump_config,
    load_config,
)
from hotfloc_core.config_base import flatten, set_dotted
from hotfloc_core.errors import ConfigError


def _write(tmp_path, data):
    p = tmp_path / 'c.yaml'
    p.write_text(yaml.safe_dump(data))
    return p


def test_default_yaml_is_exactly_the_defaults():
    assert load_config(DEFAULT_CONFIG_PATH) == HotflocConfig()
    assert DEFAULT_CONFIG_PATH.read_text() == dump_commented(HotflocConfig())


def test_dump_round_trips(tmp_path):
    cfg = load_config(overrides={'model': {'msgv': {'feat_dim': 32}}, 'reranker': 'sgv'})
    p = tmp_path / 'dump.yaml'
    p.write_text(dump_config(cfg))
    assert load_config(p) == cfg
    assert load_config(p).model.msgv.feat_dim == 32


@pytest.mark.parametrize('data, path, near', [
    ({'preprocess': {'voxel_sise_m': 0.3}}, 'preprocess.voxel_sise_m', 'voxel_size_m'),
    ({'model': {'backbone': {'chanels': [8]}}}, 'model.backbone.chanels', 'channels'),
    ({'rerankr': 'sgv'}, 'rerankr', 'reranker'),
])
def test_unknown_keys_name_path_and_nearest(tmp_path, data, path, near):
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, data))
    assert path in str(err.value)
    assert near in str(err.value)


def test_out_of_range_value_names_unit(tmp_path):
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, {'preprocess': {'voxel_size_m': -1}}))
    msg = str(err.value)
    assert 'preprocess.voxel_size_m' in msg and ' m ' in msg + ' ' and 'minimum' in msg


def test_wrong_type_and_choice_rejected(tmp_path):
    with pytest.raises(ConfigError, match='retrieval.top_k'):
        load_config(_write(tmp_path, {'retrieval': {'top_k': 'many'}}))
    with pytest.raises(ConfigError, match='reranker'):
        load_config(_write(tmp_path, {'reranker': 'ransac'}))
    with pytest.raises(ConfigError, match='runtime.device'):
        load_config(_write(tmp_path, {'runtime': {'device': 'tpu'}}))


def test_missing_file_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match='not found'):
        load_config(tmp_path / 'nope.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('a: [1, 2\n')
    with pytest.raises(ConfigError, match='invalid YAML'):
        load_config(bad)


def test_set_dotted_validates_and_copies():
    cfg = HotflocConfig()
    new = set_dotted(cfg, 'retrieval.top_k', 5)
    assert new.retrieval.top_k == 5 and cfg.retrieval.top_k == 20
    with pytest.raises(ConfigError, match='accept.min_inlier_ratio'):
        set_dotted(cfg, 'accept.min_inlier_ratio', 3.0)
    with pytest.raises(ConfigError, match='unknown key'):
        set_dotted(cfg, 'accept.nope', 1)
    assert 'model.backbone.channels' in flatten(cfg)


def test_every_shipped_recipe_loads():
    from pathlib import Path
    configs = sorted((Path(__file__).resolve().parent.parent / 'config').glob('*.yaml'))
    assert len(configs) >= 8
    for path in configs:
        if path.name == 'localiser.yaml':       # ROS parameter file, not a config tree
            continue
        load_config(path)
    release = load_config(configs[0].parent / 'train_release.yaml').train
    # the release recipe runs both stages of the separate recipes, on the shipped polar
    # recipe's worlds (varied: the mixed worlds whose later sessions may change the LiDAR)
    polar = load_config(configs[0].parent / 'train_polar_varied.yaml').train
    local = load_config(configs[0].parent / 'train_local_context.yaml').train
    assert release.polar == polar.polar and release.generate == polar.generate
    assert release.local_context.steps == local.local_context.steps
    assert release.local_context.pairs == local.local_context.pairs
    assert [p.rsplit('/', 1)[1] for p in release.local_context.data] == \
        [f'varied_{s}' for s in range(1020, 1068)]
