"""runtime.precision: which encoder arithmetic 'auto' picks, and that bf16 autocast keeps the
Encoding contract (float32 outputs, unit descriptors) with features close to float32."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hotfloc_core.config import HotflocConfig, ModelConfig
from hotfloc_core.config_base import from_dict
from hotfloc_core.errors import ConfigError
from hotfloc_core.model.network import HOTFLoc
from hotfloc_core.precision import cpu_flags, encode_dtype

torch.set_num_threads(1)


def test_auto_follows_the_cpu_flags_and_explicit_settings_win():
    native = frozenset({'avx2', 'avx512f', 'avx512_bf16'})
    plain = frozenset({'avx2', 'avx512f'})
    assert encode_dtype('auto', 'cpu', native) == torch.bfloat16
    assert encode_dtype('auto', 'cpu', frozenset({'amx_bf16'})) == torch.bfloat16
    assert encode_dtype('auto', 'cpu', plain) is None
    assert encode_dtype('auto', 'cuda', native) is None       # unmeasured there: fp32
    assert encode_dtype('fp32', 'cpu', native) is None
    assert encode_dtype('bf16', 'cpu', plain) == torch.bfloat16
    with pytest.raises(ConfigError, match='runtime.precision'):
        encode_dtype('fp16', 'cpu', native)


def test_cpu_flags_reads_the_flags_line(tmp_path):
    info = tmp_path / 'cpuinfo'
    info.write_text('processor\t: 0\nmodel name\t: X\nflags\t\t: fpu avx2 avx512_bf16\n\n'
                    'processor\t: 1\nflags\t\t: fpu\n')
    assert cpu_flags.__wrapped__(str(info)) == frozenset({'fpu', 'avx2', 'avx512_bf16'})
    assert cpu_flags.__wrapped__(str(tmp_path / 'missing')) == frozenset()


def test_config_rejects_an_unknown_precision():
    with pytest.raises(ConfigError, match=r'runtime\.precision'):
        from_dict(HotflocConfig, {'runtime': {'precision': 'half'}})


def _forest(seed: int, n: int = 3000) -> np.ndarray:
    """Ground, a few trunks and canopy blobs in a 25 m disc (metres, float32)."""
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-25, 25, (n // 2, 2)), rng.normal(0, 0.1, n // 2)]
    stems = rng.uniform(-20, 20, (12, 2))
    k = rng.integers(0, 12, n // 2)
    trunks = np.c_[stems[k] + rng.normal(0, 0.2, (n // 2, 2)), rng.uniform(0, 12, n // 2)]
    return np.r_[ground, trunks].astype(np.float32)


def test_bf16_encode_keeps_the_contract_and_stays_close_to_float32():
    cfg = ModelConfig()
    cfg.backbone.channels = [16, 32, 16]
    cfg.backbone.num_heads = [2, 4, 2]
    cfg.backbone.num_blocks = [2, 2]
    cfg.backbone.patch_size = 8
    cfg.polar.channels = [8, 16, 16, 16]
    torch.manual_seed(0)
    net = HOTFLoc.from_config(cfg)
    clouds = [_forest(0), _forest(1)]
    ref = net.encode(clouds)
    low = net.encode(clouds, torch.bfloat16)
    assert low.global_desc.dtype == torch.float32 and low.polar_maps.dtype == torch.float32
    # the polar descriptor branch stays float32: retrieval and re-ranking are float32's exactly
    assert torch.equal(low.global_desc, ref.global_desc)
    assert torch.equal(low.polar_maps, ref.polar_maps)
    for a, b in zip(low.levels, ref.levels):
        assert a.feats.dtype == torch.float32 and torch.equal(a.xyz, b.xyz)
        sim = torch.nn.functional.cosine_similarity(a.feats, b.feats, dim=1)
        assert float(sim.mean()) > 0.995
    # and it is not a no-op: bf16 arithmetic changes the features a little
    assert not torch.equal(low.levels[0].feats, ref.levels[0].feats)
