"""HOTFormerLoc-lite backbone and pyramid pooling: contract shapes, invariances, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hotfloc_core.config import BackboneConfig, PoolingConfig
from hotfloc_core.errors import ConfigError
from hotfloc_core.model.backbone import HOTFormerBackbone
from hotfloc_core.model.pooling import PyramidAttnPool

torch.set_num_threads(1)


def small_backbone(**over) -> HOTFormerBackbone:
    cfg = dict(channels=[16, 32, 16], num_heads=[2, 4, 2], num_blocks=[2, 2], octree_depth=6,
               stem_down=1, patch_size=8, dilation=4, mlp_ratio=2.0, drop_path=0.2)
    cfg.update(over)
    return HOTFormerBackbone(**cfg)


def _cloud(n: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    trunks = rng.uniform(-20, 20, (12, 2))
    tid = rng.integers(0, 12, n)
    pts = np.concatenate([trunks[tid] + rng.normal(0, 0.5, (n, 2)),
                          rng.uniform(0, 10, (n, 1))], 1)
    return torch.from_numpy(pts.astype(np.float32))


@pytest.fixture(scope='module')
def model():
    torch.manual_seed(0)
    bb = small_backbone().eval()
    pool = PyramidAttnPool([32, 16], [12, 4], 256, 2).eval()
    return bb, pool


def _run(model, clouds):
    bb, pool = model
    with torch.inference_mode():
        out = bb(clouds)
        g = pool(out.feats, [lv.batch for lv in out.levels], len(clouds))
    return out, g


def test_shapes_follow_contract(model):
    clouds = [_cloud(1500, 0), _cloud(700, 1)]
    out, g = _run(model, clouds)
    assert [lv.depth for lv in out.levels] == [5, 4, 3]
    assert [f.shape[1] for f in out.feats] == [16, 32, 16]
    for s, (lv, f) in enumerate(zip(out.levels, out.feats)):
        assert f.shape == (len(lv), model[0].channels[s]) and f.dtype == torch.float32
        assert bool(torch.isfinite(f).all())
        if s + 1 < len(out.levels):
            coarse = out.levels[s + 1]
            assert int(lv.parent.min()) >= 0 and int(lv.parent.max()) < len(coarse)
            assert torch.equal(lv.batch, coarse.batch[lv.parent])
    # centroids are metric, in the body frame: inside the cloud's bounding box
    lo, hi = clouds[1].min(0).values, clouds[1].max(0).values
    xyz = out.levels[0].centroid_m[out.levels[0].batch == 1]
    assert bool(((xyz >= lo - 1e-4) & (xyz <= hi + 1e-4)).all())
    assert g.shape == (2, 256)
    torch.testing.assert_close(g.norm(dim=1), torch.ones(2))


def test_batch_equals_single_clouds(model):
    clouds = [_cloud(1200, 2), _cloud(600, 3), _cloud(900, 4)]
    out, g = _run(model, clouds)
    for b, c in enumerate(clouds):
        single, gs = _run(model, [c])
        for s in range(3):
            mask = out.levels[s].batch == b
            torch.testing.assert_close(out.feats[s][mask], single.feats[s], atol=2e-4,
                                       rtol=1e-4)
        torch.testing.assert_close(g[b:b + 1], gs, atol=2e-5, rtol=1e-4)


def test_point_order_invariance_and_determinism(model):
    c = _cloud(1500, 5)
    perm = torch.randperm(len(c), generator=torch.Generator().manual_seed(1))
    out1, g1 = _run(model, [c])
    out2, g2 = _run(model, [c[perm]])
    out3, g3 = _run(model, [c])
    for s in range(3):
        torch.testing.assert_close(out1.feats[s], out2.feats[s], atol=2e-4, rtol=1e-4)
        assert torch.equal(out1.feats[s], out3.feats[s])
    torch.testing.assert_close(g1, g2, atol=2e-5, rtol=1e-4)
    assert torch.equal(g1, g3)


def test_descriptor_changes_with_the_scene(model):
    _, g = _run(model, [_cloud(1000, 6), _cloud(1000, 7)])
    assert float((g[0] - g[1]).norm()) > 1e-3


def test_training_gradients_reach_every_parameter():
    torch.manual_seed(1)
    bb = small_backbone(drop_path=0.0, stem_down=2).train()
    pool = PyramidAttnPool([32, 16], [12, 4], 256, 1).train()
    # a tiny cloud leaves empty dilated windows and padding everywhere
    clouds = [_cloud(400, 8), torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 0.5]])]
    out = bb(clouds)
    g = pool(out.feats, [lv.batch for lv in out.levels], 2)
    loss = g[0].dot(g[1]) + sum(f.square().mean() for f in out.feats)
    loss.backward()
    for name, p in list(bb.named_parameters()) + list(pool.named_parameters()):
        assert p.grad is not None, name
        assert bool(torch.isfinite(p.grad).all()), name
    assert any(float(p.grad.abs().sum()) > 0 for p in bb.stem.parameters())


def test_cylindrical_and_27_tap_variants_run():
    bb = small_backbone(coordinates='cylindrical', cpe_taps=27, stem_down=0,
                        octree_depth=5).eval()
    with torch.inference_mode():
        out = bb([_cloud(500, 9)])
    assert [lv.depth for lv in out.levels] == [5, 4, 3]
    assert all(bool(torch.isfinite(f).all()) for f in out.feats)


def test_from_config_and_bad_configs():
    bb = HOTFormerBackbone.from_config(BackboneConfig())
    assert bb.channels == BackboneConfig().channels
    pool = PyramidAttnPool.from_config(PoolingConfig(), bb.channels)
    assert pool.global_dim == 256
    with pytest.raises(ConfigError):
        small_backbone(octree_depth=3, stem_down=1)
    with pytest.raises(ConfigError):
        PyramidAttnPool([32, 16], [10, 4], 256)  # 14 tokens / 4 = 3 does not divide 256


@pytest.mark.parametrize('taps', [7, 27])
def test_octree_conv_gradients_are_exact(taps):
    from hotfloc_core.model.layers import ConditionalPosEnc, OctreeDownsample
    from hotfloc_core.octree import build_octree, level_layout

    tree = build_octree([_cloud(150, 11), _cloud(60, 12)], 4, 4)
    lv = tree.levels[4]
    lay = level_layout(lv.batch, 2, size=8)
    nbr = lay.padded_neighbours(tree.neighbours(4, taps))
    valid = lay.valid[:, None].double()
    g = torch.Generator().manual_seed(3)
    cpe = ConditionalPosEnc(3, taps).double()
    x = torch.randn(lay.num_rows, 3, dtype=torch.float64, generator=g, requires_grad=True)
    # the symmetric (gather-only) backward against numerical differentiation
    assert torch.autograd.gradcheck(lambda a: cpe(a, nbr, valid), (x,))
    # and against plain autograd of the explicit tap sum, including the weight gradient
    w = cpe.conv.weight
    out = cpe.conv(x * valid, nbr)
    ref = sum((x * valid)[nbr[k]] * w[k] for k in range(taps))
    torch.testing.assert_close(out, ref)
    probe = torch.randn(out.shape, dtype=torch.float64, generator=g)
    gx, gw = torch.autograd.grad((out * probe).sum(), (x, w))
    rx, rw = torch.autograd.grad((ref * probe).sum(), (x, w))
    torch.testing.assert_close(gx, rx)
    torch.testing.assert_close(gw, rw)
    down = OctreeDownsample(3, 5).double()
    target = torch.tensor([0, 3, 7, 9, 12, 17, 22, 30, 31, 8])  # row * 8 + slot, 4 parents
    xs = x[:10].detach().requires_grad_()
    assert torch.autograd.gradcheck(lambda a: down(a, target, 4), (xs,))


def test_degenerate_clouds_give_finite_unit_descriptors(model):
    clouds = [torch.zeros(1, 3), torch.full((50, 3), 2.5), _cloud(300, 10),
              torch.tensor([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])]
    out, g = _run(model, clouds)
    assert all(bool(torch.isfinite(f).all()) for f in out.feats)
    torch.testing.assert_close(g.norm(dim=1), torch.ones(4))
    assert [int((lv.batch == 0).sum()) for lv in out.levels] == [1, 1, 1]
