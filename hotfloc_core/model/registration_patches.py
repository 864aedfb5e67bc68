"""Patch expansion: group fine octants under coarse superpoints, padded to a fixed size.

Two assignments (``patch_mode``):
- ``parent``: follow the octree ``parent`` chain from the fine level to the coarsest (the paper).
- ``nearest``: each fine octant goes to its nearest coarse centroid (the reference code).
Either way each patch keeps at most K members, nearest to its superpoint first. A patch is a row
of indices into the fine level padded with the index ``n_fine`` (a dummy zero point) and a mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from hotfloc_core.errors import RegistrationError
from hotfloc_core.types import LevelFeatures

PATCH_MODES = ('parent', 'nearest')


@dataclass
class Patches:
    """index: (N_coarse, K) int64 into the fine level, padded with n_fine; mask: (N_coarse, K) bool
    True for real members; radius: (N_coarse,) float32 metres, max member distance to the node.
    K = min(patch_size, largest patch)."""

    index: torch.Tensor
    mask: torch.Tensor
    radius: torch.Tensor

    @property
    def valid(self) -> torch.Tensor:
        """(N_coarse,) bool: nodes with at least one fine member."""
        return self.mask.any(1)


def coarse_parent_of_fine(levels: list[LevelFeatures], fine_level: int = 0) -> torch.Tensor:
    """(n_fine,) int64 index of each fine octant's ancestor at the coarsest level (-1: none)."""
    idx = torch.arange(len(levels[fine_level]), device=levels[fine_level].xyz.device)
    for s in range(fine_level, len(levels) - 1):
        parent = levels[s].parent
        ok = idx >= 0
        nxt = torch.full_like(idx, -1)
        nxt[ok] = parent[idx[ok]]
        bad = (nxt >= len(levels[s + 1]))
        idx = torch.where(bad, torch.full_like(nxt, -1), nxt)
    return idx


def nearest_coarse(fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor,
                   chunk: int = 8192) -> torch.Tensor:
    """(n, 3), (N, 3) -> (n,) int64 index of the nearest coarse centroid (Euclidean)."""
    out = []
    for start in range(0, len(fine_xyz), chunk):
        out.append(torch.cdist(fine_xyz[start:start + chunk], coarse_xyz,
                               compute_mode='donot_use_mm_for_euclid_dist').argmin(1))
    if not out:
        return torch.zeros(0, dtype=torch.long, device=fine_xyz.device)
    return torch.cat(out)


def group_patches(fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor, assignment: torch.Tensor,
                  patch_size: int) -> Patches:
    """Group fine points by ``assignment`` (n,) int64 into coarse nodes (-1 = unassigned).

    fine_xyz: (n, 3); coarse_xyz: (N, 3), metres, same frame. Members are ranked by distance to
    their node and truncated to ``patch_size``.
    """
    n, N, dev = len(fine_xyz), len(coarse_xyz), fine_xyz.device
    keep = torch.nonzero(assignment >= 0, as_tuple=True)[0]
    node = assignment[keep]
    counts = torch.bincount(node, minlength=N)
    # width = the largest patch (<= patch_size): octree patches are mostly far below the cap
    width = max(1, min(int(patch_size), int(counts.max()) if keep.numel() else 1))
    index = torch.full((N, width), n, dtype=torch.long, device=dev)
    mask = torch.zeros((N, width), dtype=torch.bool, device=dev)
    radius = torch.zeros(N, dtype=fine_xyz.dtype, device=dev)
    if keep.numel() == 0:
        return Patches(index, mask, radius)
    dist = (fine_xyz[keep] - coarse_xyz[node]).norm(dim=1)
    order = torch.argsort(dist, stable=True)
    order = order[torch.argsort(node[order], stable=True)]  # by node, nearest first
    node, keep, dist = node[order], keep[order], dist[order]
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(len(node), device=dev) - starts[node]
    sel = rank < width
    index[node[sel], rank[sel]] = keep[sel]
    mask[node[sel], rank[sel]] = True
    radius = radius.scatter_reduce(0, node[sel], dist[sel], reduce='amax', include_self=True)
    return Patches(index, mask, radius)


def build_patches(levels: list[LevelFeatures], fine_level: int, patch_size: int,
                  mode: str = 'parent') -> Patches:
    """Patches of the coarsest level of ``levels`` over the fine level ``fine_level``."""
    if mode not in PATCH_MODES:
        raise RegistrationError(f"patch mode '{mode}' is not one of {list(PATCH_MODES)}")
    fine, coarse = levels[fine_level], levels[-1]
    if mode == 'parent':
        assignment = coarse_parent_of_fine(levels, fine_level)
    else:
        assignment = nearest_coarse(fine.xyz, coarse.xyz)
    return group_patches(fine.xyz, coarse.xyz, assignment, patch_size)


def gather_padded(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (n, C), index (..., K) with pad index n -> (..., K, C); padded rows are zeros."""
    pad = torch.zeros(1, values.shape[1], dtype=values.dtype, device=values.device)
    return torch.cat([values, pad], 0)[index]
