"""HOTFLoc network wrapper: encode contract, fingerprint, safetensors weights I/O errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from hotfloc_core.config import ModelConfig
from hotfloc_core.errors import ModelError
from hotfloc_core.model import network as network_mod
from hotfloc_core.model.network import HOTFLoc, load_network, read_metadata, save_network
from hotfloc_core.types import Encoding

torch.set_num_threads(1)


def small_cfg() -> ModelConfig:
    cfg = ModelConfig()
    cfg.backbone.channels = [16, 32, 16]
    cfg.backbone.num_heads = [2, 4, 2]
    cfg.backbone.num_blocks = [2, 2]
    cfg.backbone.patch_size = 8
    cfg.pooling.mixer_depth = 1
    cfg.polar.enabled = False     # the paper's descriptor; test_polar.py covers the polar one
    return cfg


def _cloud(n: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy((rng.normal(0, 8, (n, 3)) * [1, 1, 0.3]).astype(np.float32))


@pytest.fixture(scope='module')
def net() -> HOTFLoc:
    torch.manual_seed(0)
    return HOTFLoc.from_config(small_cfg())


def test_encode_contract(net):
    clouds = [_cloud(900, 0), _cloud(500, 1).numpy()]
    enc = net.encode(clouds)
    assert isinstance(enc, Encoding) and enc.batch_size == 2
    assert len(enc.levels) == 3 and net.level_dims == [16, 32, 16]
    assert enc.global_desc.shape == (2, 256) and enc.global_desc.dtype == torch.float32
    torch.testing.assert_close(enc.global_desc.norm(dim=1), torch.ones(2))
    for s, lv in enumerate(enc.levels):
        assert lv.feats.shape == (len(lv), net.level_dims[s])
        assert lv.xyz.shape == (len(lv), 3) and lv.xyz.dtype == torch.float32
        assert lv.batch.dtype == torch.int64 and lv.parent.dtype == torch.int64
        assert not lv.feats.requires_grad
    assert bool((enc.levels[-1].parent == -1).all())
    for s in range(2):
        fine, coarse = enc.levels[s], enc.levels[s + 1]
        assert bool((fine.parent >= 0).all()) and int(fine.parent.max()) < len(coarse)
        # a parent's centroid is near its children (octant sizes: <= 8 cells of a 60 m box)
        gap = (fine.xyz - coarse.xyz[fine.parent]).norm(dim=1)
        assert float(gap.max()) < 30.0
    # Encoding.cloud(b) extracts cloud 1 with the same features as encoding it alone
    alone = net.encode([clouds[1]])
    for a, b in zip(enc.cloud(1), alone.levels):
        torch.testing.assert_close(a.feats, b.feats, atol=2e-4, rtol=1e-4)
        assert torch.equal(a.parent, b.parent)
    assert net.msgv is not None and net.registration is not None


def test_forward_has_grad_and_train_flag_restored(net):
    net.train()
    enc = net([_cloud(400, 2)])
    assert enc.global_desc.requires_grad
    net.encode([_cloud(400, 2)])
    assert net.training
    net.eval()


def test_save_load_roundtrip(net, tmp_path):
    path = tmp_path / 'w.safetensors'
    save_network(net, path, {'epoch': 3, 'note': 'unit test'})
    meta = read_metadata(path)
    assert meta['note'] == 'unit test' and json.loads(meta['epoch']) == 3
    assert meta['fingerprint'] == net.fingerprint()
    loaded = load_network(path)
    assert loaded.fingerprint() == net.fingerprint()
    c = _cloud(700, 3)
    torch.testing.assert_close(loaded.encode([c]).global_desc, net.encode([c]).global_desc)


def test_fingerprint_tracks_weights_and_config(net):
    fp = net.fingerprint()
    other = HOTFLoc.from_config(small_cfg(), heads=False)
    other.load_state_dict({k: v for k, v in net.state_dict().items()
                           if k.startswith(('backbone.', 'pooling.'))})
    with torch.no_grad():
        other.pooling.queries[0][0, 0] += 1.0
    assert other.fingerprint() != fp
    assert net.fingerprint() == fp


def test_fingerprint_ignores_registration_inference_settings_only(net, tmp_path):
    """Maps stay valid when an inference setting changes (no tensor or map entry depends on
    it); any other config change is a different model. The stored file still round-trips."""
    import dataclasses

    from hotfloc_core.config import REGISTRATION_INFERENCE_KEYS

    def variant(**reg) -> HOTFLoc:
        cfg = small_cfg()
        cfg.registration = dataclasses.replace(cfg.registration, **reg)
        other = HOTFLoc.from_config(cfg)
        other.load_state_dict(net.state_dict())
        return other

    fp = net.fingerprint()
    tuned = variant(spectral_top=7, num_correspondences=64, hypotheses='yaw',
                    acceptance_radius_m=1.0)
    assert tuned.fingerprint() == fp
    assert {'spectral_top', 'num_correspondences', 'hypotheses'} <= set(
        REGISTRATION_INFERENCE_KEYS)
    assert variant(sigma_d_m=3.0).fingerprint() != fp
    save_network(tuned, tmp_path / 'tuned.safetensors')
    loaded = load_network(tmp_path / 'tuned.safetensors')
    assert loaded.registration.spectral_top == 7 and loaded.fingerprint() == fp


def test_load_errors(net, tmp_path, monkeypatch):
    with pytest.raises(ModelError, match='not found'):
        load_network(tmp_path / 'missing.safetensors')
    bad = tmp_path / 'corrupt.safetensors'
    bad.write_bytes(b'\x00' * 64)
    with pytest.raises(ModelError, match='safetensors'):
        load_network(bad)
    good = tmp_path / 'good.safetensors'
    save_network(net, good)
    truncated = tmp_path / 'truncated.safetensors'
    truncated.write_bytes(good.read_bytes()[:-1000])
    with pytest.raises(ModelError):
        load_network(truncated)
    # weights that do not match the stored model config
    from safetensors.torch import load_file, save_file

    state = load_file(str(good))
    meta = read_metadata(good)
    cfg = json.loads(meta['model_config'])
    cfg['backbone']['channels'] = [16, 48, 16]
    cfg['backbone']['num_heads'] = [2, 4, 2]
    save_file(state, str(tmp_path / 'mismatch.safetensors'),
              metadata={'model_config': json.dumps(cfg)})
    with pytest.raises(ModelError, match='do not match'):
        load_network(tmp_path / 'mismatch.safetensors')
    save_file(state, str(tmp_path / 'nometa.safetensors'))
    with pytest.raises(ModelError, match='model_config'):
        load_network(tmp_path / 'nometa.safetensors')
    # a tampered tensor is caught by the fingerprint
    key = next(iter(state))
    state[key] = state[key] + 1
    save_file(state, str(tmp_path / 'tampered.safetensors'), metadata=meta)
    with pytest.raises(ModelError, match='fingerprint'):
        load_network(tmp_path / 'tampered.safetensors')
    # path=None -> the default weights; absent -> a clear error
    monkeypatch.setattr(network_mod, 'default_weights_path',
                        lambda: tmp_path / 'nowhere' / 'cpu-small.safetensors')
    with pytest.raises(ModelError, match='no trained weights found'):
        load_network(None)


def test_default_weights_path_source_tree_then_share_dir(tmp_path, monkeypatch):
    import sys
    import types

    p = network_mod.default_weights_path()
    assert p.name == 'cpu-small.safetensors' and p.parent.name == 'weights'
    source, share = tmp_path / 'src' / 'weights', tmp_path / 'share' / 'hotfloc_ros' / 'weights'
    monkeypatch.setattr(network_mod, 'SOURCE_WEIGHTS_DIR', source)
    fake = types.ModuleType('ament_index_python.packages')
    fake.get_package_share_directory = lambda pkg: str(tmp_path / 'share' / pkg)
    monkeypatch.setitem(sys.modules, 'ament_index_python.packages', fake)
    assert network_mod.default_weights_path() == source / 'cpu-small.safetensors'  # neither
    share.mkdir(parents=True)
    (share / 'cpu-small.safetensors').write_bytes(b'x')
    assert network_mod.default_weights_path() == share / 'cpu-small.safetensors'
    source.mkdir(parents=True)
    (source / 'cpu-small.safetensors').write_bytes(b'x')
    assert network_mod.default_weights_path() == source / 'cpu-small.safetensors'


def test_shipped_weights_load_and_match_the_default_model_config():
    """The shipped file must load (fingerprint intact) with exactly the default model config, so
    maps, docs and config/default.yaml describe the network every command loads."""
    import dataclasses

    from hotfloc_core.config import ModelConfig
    from hotfloc_core.model.network import load_network

    path = network_mod.SOURCE_WEIGHTS_DIR / network_mod.DEFAULT_WEIGHTS_NAME
    net = load_network(path)
    assert dataclasses.asdict(net.model_cfg) == dataclasses.asdict(ModelConfig())
    assert net.registration.num_correspondences == ModelConfig().registration.num_correspondences
