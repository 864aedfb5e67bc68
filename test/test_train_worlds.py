"""`train.generate`: the simulator worlds `hotfloc train` writes first where they are missing."""

import json

import pytest

from hotfloc_core.config import HotflocConfig
from hotfloc_core.config_base import from_dict
from hotfloc_core.errors import ConfigError
from hotfloc_core.train.worlds import ensure_worlds, planned_worlds, seed_range


def from_dict_config(data: dict) -> HotflocConfig:
    return from_dict(HotflocConfig, data)


def _train_cfg(tmp_path, **generate):
    return from_dict_config({'train': {
        'data': [str(tmp_path / 'train')], 'val_data': [str(tmp_path / 'val' / 'tiny_9')],
        'polar': {'fusion_data': [str(tmp_path / 'fusion')]},
        'generate': generate}}).train


def test_seed_ranges_parse_and_bad_ones_name_the_part():
    assert seed_range('1000-1003,1010') == [1000, 1001, 1002, 1003, 1010]
    assert seed_range('') == [] and seed_range(' 5 ') == [5]
    with pytest.raises(ConfigError, match="'9-3' runs backwards"):
        seed_range('1,9-3')
    with pytest.raises(ConfigError, match="'a-b' is not N or N-M"):
        seed_range('a-b')


def test_plan_names_each_world_folder(tmp_path):
    cfg = _train_cfg(tmp_path, train_seeds='1-3', fusion_seeds='7', val_worlds=True,
                     preset='tiny')
    plan = planned_worlds(cfg)
    assert [(j.folder.relative_to(tmp_path).as_posix(), j.preset, j.seed) for j in plan] == [
        ('train/tiny_1', 'tiny', 1), ('train/tiny_2', 'tiny', 2), ('train/tiny_3', 'tiny', 3),
        ('fusion/tiny_7', 'tiny', 7), ('val/tiny_9', 'tiny', 9)]
    assert planned_worlds(_train_cfg(tmp_path)) == []          # nothing asked, nothing planned


def test_plan_errors_are_clear(tmp_path):
    cfg = from_dict_config({'train': {'val_data': [str(tmp_path / 'my_val')],
                                      'generate': {'val_worlds': True}}}).train
    with pytest.raises(ConfigError, match='not named <preset>_<seed>'):
        planned_worlds(cfg)
    cfg = from_dict_config({'train': {'generate': {'train_seeds': '1'}}}).train
    with pytest.raises(ConfigError, match='train.data names no folder'):
        planned_worlds(cfg)
    cfg = _train_cfg(tmp_path, train_seeds='1', preset='nosuch')
    with pytest.raises(ConfigError, match='unknown simulator preset'):
        ensure_worlds(cfg, progress=False)


def test_missing_worlds_are_written_once_and_complete_ones_kept(tmp_path):
    cfg = _train_cfg(tmp_path, train_seeds='4', val_worlds=True, preset='tiny', submaps=3)
    made = ensure_worlds(cfg, progress=False)
    assert [j.folder.name for j in made] == ['tiny_4', 'tiny_9']
    world = json.loads((tmp_path / 'train' / 'tiny_4' / 'world.json').read_text())
    assert world['seed'] == 4 and [s['num_submaps'] for s in world['sessions']] == [3, 3]
    assert (tmp_path / 'val' / 'tiny_9' / 'folders' / 'session_00').is_dir()
    stamp = (tmp_path / 'train' / 'tiny_4' / 'world.json').stat().st_mtime_ns
    assert ensure_worlds(cfg, progress=False) == []              # resumable: nothing redone
    assert (tmp_path / 'train' / 'tiny_4' / 'world.json').stat().st_mtime_ns == stamp
