"""Cross-source re-ranking by terrain: ground submaps against aerial (ALS) map entries.

A ground LiDAR and a nadir ALS flight see different trees (trunks and the lower canopy from
below, crowns from above), but the same ground. Every cloud (its level-0 octant centroids,
body frame, metres) becomes a digital elevation model (DEM) on a square grid: the lowest
point per ``CELL_M`` column, kept where it lies within ``GROUND_BAND_M`` of the lowest one of
its 5 x 5 neighbourhood (columns that only hold canopy are dropped), smoothed (masked
Gaussian), and its gradient. The query is first levelled by the direction of its tree
trunks (``up_from_trunks``, from its preprocessed points, which the localiser computes at
encoding when the map is aerial): the body frame of a ground robot is tilted by its mount and
the slope it stands on (6-15 deg median in the simulator's ``mixed`` worlds), and 1 deg of tilt
is 0.5 m of height at 30 m; trunks are near-vertical, so the principal direction of the
locally linear points measures gravity to ~1.5 deg (median), where the ground plane (which
includes the terrain's own slope) is off by 3-12 deg. Aerial tiles are not levelled: their
frames are axis-aligned with the map (``database.is_aerial_map``), z up.

Two DEMs are compared over every yaw (``YAW_STEPS``) and every shift (FFT cross-correlation
of masked moments) with at least ``MIN_OVERLAP_M2`` of common ground:

- ``rmse``: the height RMS difference after the best vertical offset (metres; the score is its
  negative at the best pose);
- ``grad``: the normalised cross-correlation of the two gradient fields after removing their
  mean over the overlap (insensitive to a residual tilt, a constant gradient).

The re-rank score of a candidate is the sum of the two cues and the Scan Context similarity of
the two clouds' level-0 centroids (1 - distance), each standardised over the candidate list;
``scores`` are its logistic (0.5 = an average candidate). Measured on the simulator's aerial
maps (docs/evaluation.md, "Cross-source").

The candidate side (DEM, gradient and Scan Context) depends only on the map
entry and is memoised per LevelFeatures object, as MSGV does.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.weak import WeakIdKeyDictionary

from hotfloc_core.rerank.scores import check_lengths, finite_scores, order_by_score
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)

CELL_M = 2.0                 # DEM cell (metres)
HALF_M = 32.0                # the DEM covers [-HALF_M, HALF_M)^2 around the body origin
YAW_STEPS = 36               # yaws tried (10 deg apart)
MIN_OVERLAP_M2 = 800.0       # common ground a comparison needs
GROUND_BAND_M = 1.5          # a column's lowest point within this of its neighbourhood's
SMOOTH_CELLS = 1.0           # Gaussian sigma of the DEM smoothing (cells)
TRUNK_NEIGHBOURS = 12        # k of the local PCA that finds linear (trunk) points
TRUNK_LINEARITY = 0.8        # (l1 - l2) / l1 of a trunk point
TRUNK_CENTRES = 6000         # points whose neighbourhoods vote (evenly strided), at most
CUE_WEIGHTS = (1.0, 1.0, 1.0)  # rmse, grad, scan context (standardised over the list)

_MEMO_LOCK = threading.Lock()
_CANDIDATE_MEMO: WeakIdKeyDictionary = WeakIdKeyDictionary()


@dataclass
class TerrainGrid:
    """Levelled DEMs of one cloud at Y yaws: (Y, G, G) float64 each; masks are 0/1."""

    z: torch.Tensor          # smoothed lowest ground height (metres)
    z_mask: torch.Tensor
    gx: torch.Tensor         # central-difference gradient along x / y (metres per cell)
    gy: torch.Tensor
    g_mask: torch.Tensor


def up_from_trunks(xyz: np.ndarray) -> np.ndarray | None:
    """Unit (3,) float64 up direction in the cloud's frame from its trunks, or None.

    xyz: (N, 3) body-frame points (metres; preprocessed points: the level-0 octants are too
    coarse for trunks). Points whose k nearest neighbours are linear (PCA) and point within
    30 deg of the body z axis vote (at most ``TRUNK_CENTRES`` of them, evenly strided); the
    principal axis of the votes (linearity-weighted scatter), re-estimated in narrowing cones,
    is up. None when fewer than 20 points vote (no trunks: a field, a road).
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) <= TRUNK_NEIGHBOURS:
        return None
    centres = pts[::max(1, -(-len(pts) // TRUNK_CENTRES))]
    _, nb = cKDTree(pts).query(centres, TRUNK_NEIGHBOURS)
    local = pts[nb] - pts[nb].mean(1, keepdims=True)
    w, v = np.linalg.eigh(np.einsum('nki,nkj->nij', local, local))
    linearity = (w[:, 2] - w[:, 1]) / np.maximum(w[:, 2], 1e-12)
    axis = v[:, :, 2] * np.where(v[:, 2, 2:3] < 0, -1.0, 1.0)
    up = np.array([0.0, 0.0, 1.0])
    linear = linearity > TRUNK_LINEARITY
    for cone_deg in (30.0, 15.0, 8.0, 5.0):
        vote = linear & (axis @ up > math.cos(math.radians(cone_deg)))
        if vote.sum() < 20:
            return None
        scatter = (axis[vote] * linearity[vote, None]).T @ axis[vote]
        up = np.linalg.eigh(scatter)[1][:, 2]
        up = up if up[2] > 0 else -up
    return up


def _levelled(xyz: torch.Tensor, up: np.ndarray | None) -> torch.Tensor:
    """(N, 3) float64 points turned so that ``up`` (3,) is +z (unchanged when None)."""
    from hotfloc_core.model.ground import levelling_rotation

    if up is None:
        return xyz.double()
    return xyz.double() @ torch.from_numpy(levelling_rotation(up)).T


def _gauss_kernel(sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(2.5 * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float64)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k[:, None] * k[None, :]
    return (k / k.sum())[None, None]


def terrain_grids(xyz: torch.Tensor, yaws_rad: torch.Tensor,
                  up: np.ndarray | None = None) -> TerrainGrid:
    """DEMs of one cloud ((N, 3) metres, body frame; levelled by ``up`` (3,) when given)
    turned by each of ``yaws_rad`` (Y,)."""
    g = int(round(2 * HALF_M / CELL_M))
    pts = _levelled(xyz.detach().cpu().reshape(-1, 3), up)
    pts = pts[torch.isfinite(pts).all(1)]
    c, s = torch.cos(yaws_rad.double()), torch.sin(yaws_rad.double())
    x = c[:, None] * pts[None, :, 0] - s[:, None] * pts[None, :, 1]        # (Y, N)
    y = s[:, None] * pts[None, :, 0] + c[:, None] * pts[None, :, 1]
    i = torch.floor((x + HALF_M) / CELL_M).long()
    j = torch.floor((y + HALF_M) / CELL_M).long()
    ok = (i >= 0) & (i < g) & (j >= 0) & (j < g)
    nyaw = len(yaws_rad)
    flat = (torch.arange(nyaw)[:, None] * g * g + i * g + j)[ok]
    zmin = torch.full((nyaw * g * g,), math.inf, dtype=torch.float64)
    zmin.scatter_reduce_(0, flat, pts[:, 2].expand(nyaw, -1)[ok], 'amin')
    zmin = zmin.view(nyaw, 1, g, g)
    occupied = torch.isfinite(zmin)
    # Lowest point of the 5 x 5 neighbourhood (min pooling = -max pooling of -z).
    neigh = -F.max_pool2d(torch.where(occupied, -zmin, -math.inf), 5, 1, 2)
    ground = occupied & (zmin <= neigh + GROUND_BAND_M)
    gm = ground.double()
    kernel = _gauss_kernel(SMOOTH_CELLS)
    pad = kernel.shape[-1] // 2
    num = F.conv2d(torch.where(ground, zmin, 0.0), kernel, padding=pad)
    den = F.conv2d(gm, kernel, padding=pad)
    z = torch.where(ground, num / den.clamp_min(1e-9), 0.0)
    gx, gy, both = torch.zeros_like(z), torch.zeros_like(z), torch.zeros_like(z)
    gx[..., 1:-1, :] = (z[..., 2:, :] - z[..., :-2, :]) / 2
    gy[..., :, 1:-1] = (z[..., :, 2:] - z[..., :, :-2]) / 2
    both[..., 1:-1, 1:-1] = (gm[..., 2:, 1:-1] * gm[..., :-2, 1:-1] * gm[..., 1:-1, 2:] *
                             gm[..., 1:-1, :-2] * gm[..., 1:-1, 1:-1])
    return TerrainGrid(z[:, 0], gm[:, 0], (gx * both)[:, 0], (gy * both)[:, 0], both[:, 0])


def _centred(grid: TerrainGrid) -> torch.Tensor:
    """(Y, G, G) DEM heights minus their mean over the valid cells, 0 elsewhere (the vertical
    offset is free in both cues; centring keeps float32 sums of squares exact enough)."""
    m = grid.z_mask
    mean = (grid.z * m).sum((-2, -1), keepdim=True) / m.sum((-2, -1), keepdim=True).clamp_min(1)
    return (grid.z - mean) * m


def compare_grids(cands: TerrainGrid, query: TerrainGrid) -> tuple[np.ndarray, np.ndarray]:
    """cands: T grids at yaw 0 ((T, G, G)); query: Y yaws ((Y, G, G)).

    Every statistic over the overlap of a tile cell p + t and a query cell p is a sum over p,
    so one FFT cross-correlation (zero-padded to 2G, float32) gives it at every shift t: the
    count n, the sums of a, b, ab, a^2, b^2 over the cells valid in both.

    -> (rmse (T,) float64 metres at the best yaw and shift, inf where no pose overlaps enough;
    grad (T,) float64 gradient correlation in [-1, 1] at its best pose, -1 where none)."""
    need = MIN_OVERLAP_M2 / CELL_M ** 2
    size = 2 * cands.z.shape[-1]

    def tile(x):                       # (T, G, G) -> (T, 1, F) spectrum
        return torch.fft.rfft2(x[:, None].float(), s=(size, size))

    def query_(x):                     # (Y, G, G) -> (1, Y, F) conjugate spectrum
        return torch.fft.rfft2(x[None].float(), s=(size, size)).conj()

    def back(spec):                    # -> (T, Y, 2G, 2G) sums at every shift
        return torch.fft.irfft2(spec, s=(size, size))

    ta, qb = _centred(cands), _centred(query)
    ftm, fqm = tile(cands.z_mask), query_(query.z_mask)
    fta, fqb = tile(ta), query_(qb)
    n = back(ftm * fqm).round()
    nn = n.clamp_min(1.0)
    sa, sb = back(fta * fqm), back(ftm * fqb)
    cov = back(fta * fqb) - sa * sb / nn
    va = back(tile(ta * ta) * fqm) - sa * sa / nn
    vb = back(ftm * query_(qb * qb)) - sb * sb / nn
    mse = ((va + vb - 2 * cov) / nn).clamp_min(0.0)
    mse = torch.where(n >= need, mse, torch.full_like(mse, math.inf))
    rmse = mse.flatten(1).min(1).values.double().sqrt()

    fgm, fqgm = tile(cands.g_mask), query_(query.g_mask)
    fgx, fgy = tile(cands.gx), tile(cands.gy)
    fqx, fqy = query_(query.gx), query_(query.gy)
    n1 = back(fgm * fqgm).round()
    nn1 = n1.clamp_min(1.0)
    sax, say = back(fgx * fqgm), back(fgy * fqgm)
    sbx, sby = back(fgm * fqx), back(fgm * fqy)
    cov = back(fgx * fqx + fgy * fqy) - (sax * sbx + say * sby) / nn1
    va = back(tile(cands.gx ** 2 + cands.gy ** 2) * fqgm) - (sax ** 2 + say ** 2) / nn1
    vb = back(fgm * query_(query.gx ** 2 + query.gy ** 2)) - (sbx ** 2 + sby ** 2) / nn1
    ncc = cov / torch.sqrt((va.clamp_min(0.0) * vb.clamp_min(0.0)).clamp_min(1e-12))
    ncc = torch.where(n1 >= need, ncc, torch.full_like(ncc, -1.0))
    grad = ncc.flatten(1).max(1).values.double()
    return rmse.numpy(), grad.numpy()


def _standardised(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    finite = np.isfinite(x)
    if finite.sum() < 2:
        return np.where(finite, 0.0, -3.0)
    mu, sd = x[finite].mean(), x[finite].std()
    return np.where(finite, (x - mu) / max(sd, 1e-9), -3.0)


def standardised_cues(cue: dict) -> np.ndarray:
    """(k, 3) float64: the cues of ``TerrainReranker.cues`` (or lists of them), each oriented so
    that higher is better (-rmse, grad, scan_context) and standardised over the k candidates;
    the re-rank score is this times ``CUE_WEIGHTS``."""
    return np.stack([_standardised(-np.asarray(cue['rmse'], dtype=np.float64)),
                     _standardised(cue['grad']), _standardised(cue['scan_context'])], 1)


class TerrainReranker:
    """Cross-source re-ranking (ground query, aerial map entries) by terrain and Scan Context."""

    name = 'terrain'
    needs_up = True     # rerank(..., up=): the query's up direction (``up_from_trunks``)

    def __init__(self, weights: tuple[float, float, float] = CUE_WEIGHTS):
        self.weights = np.asarray(weights, dtype=np.float64)
        self.yaws = torch.arange(YAW_STEPS, dtype=torch.float64) * (2 * math.pi / YAW_STEPS)

    def _candidate(self, level: LevelFeatures):
        with _MEMO_LOCK:
            hit = _CANDIDATE_MEMO.get(level)
        if hit is not None:
            return hit
        from hotfloc_core.eval.peers.scan_context import scan_context

        xyz = level.xyz.detach().cpu()
        entry = (terrain_grids(xyz, torch.zeros(1, dtype=torch.float64)),
                 scan_context(xyz.numpy()))
        with _MEMO_LOCK:
            _CANDIDATE_MEMO[level] = entry
        return entry

    def cues(self, query_levels: list[LevelFeatures],
             candidate_levels_list: list[list[LevelFeatures]],
             up: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Per candidate (k,) float64: 'rmse' (metres), 'grad' ([-1, 1]), 'scan_context'
        (1 - Scan Context distance). ``up``: the query's up direction (3,) in its body frame
        (None: its body z)."""
        from hotfloc_core.eval.peers.scan_context import sc_distance, scan_context

        qxyz = query_levels[0].xyz.detach().cpu()
        query = terrain_grids(qxyz, self.yaws, up)
        entries = [self._candidate(levels[0]) for levels in candidate_levels_list]
        cands = TerrainGrid(*(torch.cat([getattr(e[0], k) for e in entries])
                              for k in ('z', 'z_mask', 'gx', 'gy', 'g_mask')))
        rmse, grad = compare_grids(cands, query)
        sc, _ = sc_distance(scan_context(qxyz.numpy()), np.stack([e[1] for e in entries]))
        return {'rmse': rmse, 'grad': grad, 'scan_context': 1.0 - np.asarray(sc, np.float64)}

    def rerank(self, query_levels: list[LevelFeatures],
               candidate_levels_list: list[list[LevelFeatures]],
               retrieval_scores: np.ndarray, up: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        retrieval = check_lengths(candidate_levels_list, retrieval_scores)
        if len(retrieval) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float64)
        cue = self.cues(query_levels, candidate_levels_list, up)
        z = standardised_cues(cue) @ self.weights
        z = finite_scores(z, self.name)
        return order_by_score(z, retrieval), 0.5 * (1.0 + np.tanh(0.5 * z))
