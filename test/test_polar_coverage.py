"""Coverage-weighted yaw-aligned comparison of polar maps (model/polar.py)."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from hotfloc_core.model.polar import (
    PolarDescriptor,
    aligned_similarity,
    polar_bev,
    sector_weights,
)


def _half_disc(seed: int, n: int = 4000) -> np.ndarray:
    """Points in the half disc x < 0 (azimuths beyond +-90 deg), 2-28 m out."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(np.pi / 2, 3 * np.pi / 2, n)
    r = rng.uniform(2.0, 28.0, n)
    return np.stack([r * np.cos(az), r * np.sin(az), rng.uniform(-1, 5, n)], 1).astype(np.float32)


def test_coverage_weights_are_zero_where_the_sensor_saw_nothing_and_one_where_it_saw_enough():
    bev = polar_bev(torch.from_numpy(_half_disc(0)), 32, 64, 30.0)[None]
    w = sector_weights(bev, 32, 0.75, 6.0)[0]          # 32 columns of 2 BEV sectors
    az_centre = -np.pi + (np.arange(32) + 0.5) * 2 * np.pi / 32
    behind = np.abs(np.cos(az_centre)) > 0.2
    seen, unseen = behind & (np.cos(az_centre) < 0), behind & (np.cos(az_centre) > 0)
    assert torch.all(w[torch.from_numpy(unseen)] == 0)
    assert torch.all(w[torch.from_numpy(seen)] == 1)    # about twice the mean count: capped
    assert torch.equal(sector_weights(bev, 32, 0.75, 0.0)[0], torch.ones(32))


def test_weighted_comparison_with_full_coverage_is_the_unweighted_one():
    gen = torch.Generator().manual_seed(3)
    query, cands = torch.rand(8, 6, 16, generator=gen), torch.rand(5, 8, 6, 16, generator=gen)
    unit = lambda m: F.normalize(m, dim=(-3, -2))       # noqa: E731  columns of norm 1
    sim, shift = aligned_similarity(query, cands)
    sim_w, shift_w = aligned_similarity(unit(query), unit(cands), weighted=True)
    torch.testing.assert_close(sim_w, sim)
    assert torch.equal(shift_w, shift)


def test_a_partly_seen_place_matches_itself_only_when_unseen_columns_do_not_count():
    """The query observed 6 of 24 sector columns (a tilted, occluded or opposite-direction
    view), its true place 18 of them (6 in common), and another place has the query's
    coverage. Unobserved columns all look alike (the CNN's response to an empty sector), so
    counting them picks the other place; weighting by coverage picks the true one."""
    gen = torch.Generator().manual_seed(0)
    C, R, S = 8, 4, 24
    empty = torch.randn(C, R, 1, generator=gen)
    world = torch.randn(C, R, S, generator=gen)
    other = torch.randn(C, R, S, generator=gen)

    def observe(m: torch.Tensor, seen: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        mask = torch.zeros(S)
        mask[torch.from_numpy(seen)] = 1
        noisy = m + 0.05 * torch.randn(m.shape, generator=gen)
        return torch.where(mask.bool(), noisy, empty.expand(C, R, S)), mask

    query, q_mask = observe(world, np.r_[0:6])
    true, t_mask = observe(world, np.r_[0:18])
    other_place, o_mask = observe(other, np.r_[0:6])
    plain, _ = aligned_similarity(query, torch.stack([other_place, true]))
    assert int(plain.argmax()) == 0                      # the unobserved columns decide

    def weighted(m: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return F.normalize(m, dim=(0, 1)) * mask

    sim, shift = aligned_similarity(weighted(query, q_mask), torch.stack(
        [weighted(other_place, o_mask), weighted(true, t_mask)]), weighted=True)
    assert int(sim.argmax()) == 1 and int(shift[1]) == 0 and float(sim[1]) > 0.9


def test_branch_stores_unit_columns_times_coverage_and_keeps_its_descriptor():
    torch.manual_seed(0)
    plain = PolarDescriptor(32, 64, 30.0, (8, 16, 32), 1, 32, align_stages=2,
                            coverage_power=0.0).eval()
    cov = PolarDescriptor(32, 64, 30.0, (8, 16, 32), 1, 32, align_stages=2).eval()
    cov.load_state_dict(plain.state_dict())
    bev = polar_bev(torch.from_numpy(_half_disc(1)), 32, 64, 30.0)[None]
    with torch.no_grad():
        m0, d0 = plain.maps_and_descriptors(bev)
        m1, d1 = cov.maps_and_descriptors(bev)
    torch.testing.assert_close(d1, d0)
    w = sector_weights(bev, m1.shape[-1], 0.75, 6.0)
    torch.testing.assert_close(m1.flatten(1, 2).norm(dim=1), w, atol=1e-5, rtol=1e-5)
    assert not plain.coverage_weighted and cov.coverage_weighted


def test_weights_from_before_the_coverage_weights_load_without_them_and_keep_their_fingerprint(
        tmp_path):
    import copy
    import json

    from safetensors.torch import load_file, save_file

    from hotfloc_core.config import ModelConfig
    from hotfloc_core.model.network import HOTFLoc, load_network, read_metadata, save_network

    cfg = ModelConfig()
    cfg.backbone.channels, cfg.backbone.num_heads = [8, 16, 8], [2, 2, 2]
    cfg.backbone.num_blocks, cfg.backbone.patch_size = [1, 1], 8
    cfg.polar.channels, cfg.polar.coverage_power = [8, 16, 16, 16], 0.0
    torch.manual_seed(0)
    old = HOTFLoc.from_config(cfg, heads=False)
    path = tmp_path / 'old.safetensors'
    save_network(old, path)
    meta = read_metadata(path)          # as a release before the coverage weights wrote it
    stored = json.loads(meta['model_config'])
    del stored['polar']['coverage_power'], stored['polar']['coverage_scale']
    meta['model_config'] = json.dumps(stored)
    save_file(load_file(str(path)), str(path), metadata=meta)
    back = load_network(path, heads=False)
    assert not back.polar_weighted
    assert back.fingerprint() == old.fingerprint() == meta['fingerprint']
    cfg = copy.deepcopy(cfg)            # the same tensors with coverage weights: another model
    cfg.polar.coverage_power = 6.0
    new = HOTFLoc.from_config(cfg, heads=False)
    new.load_state_dict(old.state_dict())
    assert new.polar_weighted and new.fingerprint() != old.fingerprint()
