"""Synthetic multi-level clouds for re-ranking tests (seeded, built in code).

A *positive* candidate is the query seen from another pose (rigid motion, feature noise, a share
of the octants replaced by clutter, shuffled order); a *negative* reuses the query's features on
scrambled geometry, so feature matching finds partners but they are not rigidly consistent.
"""

from __future__ import annotations

import math

import torch

from hotfloc_core.types import LevelFeatures

LEVEL_SIZES = (300, 120, 40)
FEAT_DIMS = (16, 24, 16)
EXTENT_M = 30.0
BOX_M = torch.tensor([EXTENT_M, EXTENT_M, 0.3 * EXTENT_M])


def _uniform_box(n: int, gen: torch.Generator) -> torch.Tensor:
    """(n, 3) float32 points uniform in the centred box BOX_M (metres)."""
    return (torch.rand(n, 3, generator=gen) - 0.5) * BOX_M


def make_level(xyz: torch.Tensor, feats: torch.Tensor) -> LevelFeatures:
    n = int(xyz.shape[0])
    return LevelFeatures(xyz.float(), feats.float(), torch.full((n,), -1, dtype=torch.long),
                         torch.zeros(n, dtype=torch.long))


def random_levels(gen: torch.Generator, sizes=LEVEL_SIZES, dims=FEAT_DIMS) -> list[LevelFeatures]:
    """A query: uniform octant centroids in a 30 m box (metres), Gaussian features."""
    return [make_level(_uniform_box(n, gen), torch.randn(n, d, generator=gen))
            for n, d in zip(sizes, dims)]


def rigid(yaw_rad: float, t: tuple[float, float, float]) -> torch.Tensor:
    """T_cand_query (4, 4) float64: rotation about z then translation (metres)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T = torch.eye(4, dtype=torch.float64)
    T[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def positive_of(query: list[LevelFeatures], gen: torch.Generator, T_cand_query: torch.Tensor,
                clutter: float = 0.3, feat_noise: float = 0.1) -> list[LevelFeatures]:
    """The query moved by T_cand_query with noisy features, ``clutter`` share replaced."""
    out = []
    for lv in query:
        n = len(lv)
        xyz = lv.xyz.double() @ T_cand_query[:3, :3].T + T_cand_query[:3, 3]
        feats = lv.feats + feat_noise * torch.randn(lv.feats.shape, generator=gen)
        swap = torch.rand(n, generator=gen) < clutter
        xyz[swap] = _uniform_box(int(swap.sum()), gen).double()
        feats[swap] = torch.randn(int(swap.sum()), feats.shape[1], generator=gen)
        perm = torch.randperm(n, generator=gen)
        out.append(make_level(xyz[perm], feats[perm]))
    return out


def negative_of(query: list[LevelFeatures], gen: torch.Generator,
                feat_noise: float = 0.1) -> list[LevelFeatures]:
    """The query's features (noisy) on scrambled, uniformly random geometry."""
    out = []
    for lv in query:
        n = len(lv)
        xyz = _uniform_box(n, gen)
        feats = lv.feats + feat_noise * torch.randn(lv.feats.shape, generator=gen)
        out.append(make_level(xyz, feats))
    return out


def permuted(levels: list[LevelFeatures], gen: torch.Generator) -> list[LevelFeatures]:
    """Same clouds with the octants of every level shuffled."""
    out = []
    for lv in levels:
        perm = torch.randperm(len(lv), generator=gen)
        out.append(make_level(lv.xyz[perm], lv.feats[perm]))
    return out
