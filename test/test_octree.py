"""Octree build, Morton keys, parents, neighbours and window layouts (hotfloc_core.octree)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from hotfloc_core.errors import InputError
from hotfloc_core.octree import (
    OFFSETS_7,
    OFFSETS_27,
    build_octree,
    level_layout,
    morton_decode,
    morton_encode,
    neighbour_table,
)


def _cloud(n: int, seed: int, extent: float = 30.0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    pts = rng.normal(0, extent / 3, (n, 3)) * np.array([1.0, 1.0, 0.3])
    return torch.from_numpy(pts.astype(np.float32))


def test_morton_keys_hand_worked():
    # depth 1: cell (x=1, y=0, z=1) -> 4*1 + 2*0 + 1 = 5; (1, 1, 1) -> 7.
    cells = torch.tensor([[1, 0, 1], [1, 1, 1], [0, 0, 0]])
    assert morton_encode(cells).tolist() == [5, 7, 0]
    # depth 2: cell (3, 2, 1) = bits x=11 y=10 z=01: top level (1,1,0) -> 6, bottom (1,0,1) -> 5.
    assert morton_encode(torch.tensor([[3, 2, 1]])).tolist() == [6 * 8 + 5]
    rng = torch.Generator().manual_seed(0)
    ijk = torch.randint(0, 1024, (500, 3), generator=rng)
    assert torch.equal(morton_decode(morton_encode(ijk)), ijk)
    # parent key = key >> 3 is the key of the parent cell (ijk // 2).
    assert torch.equal(morton_encode(ijk) >> 3, morton_encode(ijk // 2))


def test_octree_hand_worked_example():
    # bbox [0, 10]^3 -> normalised corners at +-0.999.
    pts = torch.tensor([[0.0, 0.0, 0.0], [10.0, 10.0, 10.0], [0.0, 0.0, 10.0],
                        [0.0, 0.2, 10.0]])
    tree = build_octree([pts], max_depth=2, min_depth=1)
    d1, d2 = tree.levels[1], tree.levels[2]
    assert d1.keys.tolist() == [0, 1, 7]          # cells (0,0,0), (0,0,1), (1,1,1)
    assert d2.keys.tolist() == [0, 9, 63]         # cells (0,0,0), (0,0,3), (3,3,3)
    assert d2.parent.tolist() == [0, 1, 2]
    assert d1.parent.tolist() == [-1, -1, -1]
    assert d2.count.tolist() == [1, 2, 1]
    torch.testing.assert_close(d2.centroid_m[1], torch.tensor([0.0, 0.1, 10.0]))
    torch.testing.assert_close(tree.shift[0], torch.tensor([5.0, 5.0, 5.0]))
    assert d2.point_index.tolist() == [0, 2, 1, 1]


def test_each_fine_octant_parent_contains_it():
    clouds = [_cloud(3000, 1), _cloud(1500, 2, extent=10.0)]
    tree = build_octree(clouds, max_depth=6, min_depth=2)
    for d in range(6, 2, -1):
        fine, coarse = tree.levels[d], tree.levels[d - 1]
        assert torch.equal(fine.cells // 2, coarse.cells[fine.parent])
        assert torch.equal(fine.batch, coarse.batch[fine.parent])
        assert torch.equal(fine.keys >> 3, coarse.keys[fine.parent])
        # parent centroid = count-weighted mean of its children's centroids.
        w = fine.count[:, None].float()
        mean = torch.zeros_like(coarse.centroid_m).index_add_(0, fine.parent, fine.centroid_m * w)
        torch.testing.assert_close(mean / coarse.count[:, None], coarse.centroid_m,
                                   atol=1e-4, rtol=1e-5)
        # the normalised centroid lies inside its own cell.
        res = 2 ** d
        cell_lo = coarse.cells.float() / (res / 2) * 2 - 1
        cells_of_centroid = ((fine.centroid_norm + 1) * (res / 2)).floor().long()
        assert torch.equal(cells_of_centroid.clamp(0, res - 1), fine.cells)
        assert bool((coarse.centroid_norm >= cell_lo - 1e-5).all())
    # keys are sorted (batch-major Morton order) and unique at every depth.
    for lv in tree.levels.values():
        assert bool((lv.keys[1:] > lv.keys[:-1]).all())
    assert tree.levels[2].batch.unique().tolist() == [0, 1]


def test_octree_independent_of_point_order_and_batching():
    a, b = _cloud(2000, 3), _cloud(1000, 4)
    perm = torch.randperm(2000, generator=torch.Generator().manual_seed(5))
    t1 = build_octree([a, b], 6, 3)
    t2 = build_octree([a[perm], b], 6, 3)
    single = build_octree([b], 6, 3)
    for d in (6, 5, 4, 3):
        assert torch.equal(t1.levels[d].keys, t2.levels[d].keys)
        torch.testing.assert_close(t1.levels[d].centroid_m, t2.levels[d].centroid_m)
        mask = t1.levels[d].batch == 1
        torch.testing.assert_close(t1.levels[d].centroid_m[mask], single.levels[d].centroid_m)


@pytest.mark.parametrize('taps', [7, 27])
def test_neighbour_table_matches_brute_force(taps):
    tree = build_octree([_cloud(2000, 6), _cloud(800, 7)], 5, 5)
    lv = tree.levels[5]
    nb = neighbour_table(lv, taps)
    offsets = {7: OFFSETS_7, 27: OFFSETS_27}[taps]
    lookup = {(int(b), *map(int, c)): i for i, (b, c) in enumerate(zip(lv.batch, lv.cells))}
    for i in range(0, len(lv), 37):
        for k, off in enumerate(offsets.tolist()):
            c = lv.cells[i] + torch.tensor(off)
            expect = lookup.get((int(lv.batch[i]), *map(int, c)), len(lv))
            assert int(nb[i, k]) == expect
    centre = {7: 0, 27: 13}[taps]
    assert torch.equal(nb[:, centre], torch.arange(len(lv)))


def test_cylindrical_octree_in_cube():
    tree = build_octree([_cloud(1000, 8)], 5, 3, coordinates='cylindrical')
    assert bool((tree.points_norm.abs() <= 1).all())
    lv = tree.levels[5]
    assert int(lv.count.sum()) == 1000


def test_bad_input_raises():
    with pytest.raises(InputError):
        build_octree([torch.zeros(0, 3)], 5, 3)
    with pytest.raises(InputError):
        build_octree([torch.tensor([[0.0, float('nan'), 1.0]])], 5, 3)
    with pytest.raises(InputError):
        build_octree([], 5, 3)


@pytest.mark.parametrize('dilation,counts', [(1, (70, 32, 5)), (4, (70, 32, 5)),
                                             (1, (70, 5, 32)), (4, (3, 64))])
def test_level_layout_windows(dilation, counts):
    batch = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    lay = level_layout(batch, len(counts), size=8, dilation=dilation)
    block = 8 * dilation
    assert lay.num_rows % block == 0
    assert not bool(lay.valid[lay.sink])
    assert int(lay.valid.sum()) == len(batch)
    assert len(set(lay.slot.tolist())) == len(batch)
    x = torch.arange(len(batch), dtype=torch.float32)[:, None] + 1
    rows = lay.scatter(x)
    assert torch.equal(lay.gather(rows), x)
    for dilated in (False, True):
        w = lay.windows(rows, dilated)
        assert w.shape == (lay.num_windows, 8, 1)
        assert torch.equal(lay.unwindows(w, dilated), rows)
        # every window holds tokens of one cloud only
        tok = w[..., 0].long() - 1  # -1 = padding
        for wi in range(lay.num_windows):
            members = tok[wi][tok[wi] >= 0]
            assert len(set(batch[members].tolist())) <= 1
            if len(members):
                assert int(lay.window_batch[wi]) == int(batch[members[0]])
        mask = lay.attention_mask(dilated)
        assert bool(mask.any(-1).all())
        assert torch.equal(lay.window_valid(dilated), tok >= 0)
    if dilation == 4 and counts[0] == 70:
        # a dilated window holds every 4th token of a block of 32 consecutive rows.
        w = lay.windows(rows, True)[0, :, 0]
        assert w.tolist() == [1 + 4 * j for j in range(8)]
