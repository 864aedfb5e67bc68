"""Polar bird's-eye-view branch: the yaw-invariant global descriptor of HOTFLoc (cpu-small).

A preprocessed cloud ((N, 3) float32 metres, body frame, z up) is binned into a rings x sectors
polar grid around the sensor (``polar_bev``): per bin the log point count, the log counts of
height slices above the bin's lowest point (local ground), the height span, the local ground
height relative to the ground near the robot and the occupancy. A yaw of the robot is a circular
shift of that image along the sector axis. A small CNN with circular padding along sectors keeps
that shift (equivariant up to its stride), and the pooling over sectors (mean, max and the
magnitudes of the first azimuth harmonics, per channel and ring) removes it, so the descriptor is
invariant to yaw by construction rather than by augmentation.

``PolarDescriptor.forward(clouds) -> (B, D)`` unit-norm descriptors; ``bev(clouds)`` and
``forward_bev(bev)`` split the fixed binning from the learned part (training caches the
binning). ``maps_and_descriptors(bev)`` also returns the CNN's feature map after
``align_stages`` stages, (B, C_a, R_a, S_a): map databases store it per entry, and the ``polar``
re-ranker compares it yaw-aligned (``aligned_similarity``). With ``coverage_power`` > 0 each
sector column of that map is stored as a unit vector times how well the sensor observed it
(``sector_weights``), and the comparison weights every aligned column pair by the product of
their coverages: a tilted or occluded sensor leaves sectors nearly empty, and a pass in the
opposite direction sees the other half of the world, so only columns both clouds observed
should decide the similarity (Scan Context skips empty columns for the same reason).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hotfloc_core.errors import ConfigError

# Upper edges (metres above the bin's lowest point) of the height slices; the last is open.
SLICE_EDGES_M = (0.25, 1.0, 2.5, 5.0, 10.0, 20.0)
BEV_CHANNELS = 1 + (len(SLICE_EDGES_M) + 1) + 3
GROUND_RINGS_FRACTION = 1 / 3   # rings whose ground heights set the robot's ground level


def polar_bev(points: Tensor, rings: int, sectors: int, max_radius_m: float) -> Tensor:
    """(N, 3) float32 body-frame points (metres) -> (BEV_CHANNELS, rings, sectors) float32.

    Channels: log1p count; log1p counts of the height slices above the bin's lowest point
    (``SLICE_EDGES_M``); height span / 10 m; bin ground (lowest z) minus the median ground of
    the inner third of the rings, / 5 m; occupancy (0/1). Empty bins are 0 everywhere.
    Sector 0 starts at azimuth -pi; sectors run counter-clockwise (a yaw of +2 pi / sectors
    moves content to the next sector).
    """
    pts = points.reshape(-1, 3).to(torch.float32)
    out = pts.new_zeros(BEV_CHANNELS, rings, sectors)
    r = torch.hypot(pts[:, 0], pts[:, 1])
    keep = (r < max_radius_m) & torch.isfinite(pts).all(1)
    pts, r = pts[keep], r[keep]
    if len(pts) == 0:
        return out
    ring = (r * (rings / max_radius_m)).long().clamp_(0, rings - 1)
    theta = torch.atan2(pts[:, 1], pts[:, 0]) + math.pi
    sector = (theta * (sectors / (2 * math.pi))).long().remainder_(sectors)
    flat = ring * sectors + sector
    nbins = rings * sectors
    z = pts[:, 2]
    count = torch.zeros(nbins).index_add_(0, flat, torch.ones_like(z))
    zmin = torch.full((nbins,), float('inf')).scatter_reduce_(0, flat, z, 'amin')
    zmax = torch.full((nbins,), float('-inf')).scatter_reduce_(0, flat, z, 'amax')
    occupied = count > 0
    zmin = torch.where(occupied, zmin, torch.zeros_like(zmin))
    zmax = torch.where(occupied, zmax, torch.zeros_like(zmax))
    height = z - zmin[flat]
    edges = torch.tensor(SLICE_EDGES_M, dtype=torch.float32)
    slice_id = torch.bucketize(height, edges, right=True)
    slices = torch.zeros((len(SLICE_EDGES_M) + 1) * nbins).index_add_(
        0, slice_id * nbins + flat, torch.ones_like(z)).view(-1, nbins)
    inner = occupied.view(rings, sectors)[:max(1, int(rings * GROUND_RINGS_FRACTION))]
    ground_near = zmin.view(rings, sectors)[:inner.shape[0]][inner]
    ground0 = ground_near.median() if len(ground_near) else zmin[occupied].median()
    feats = [torch.log1p(count)[None], torch.log1p(slices), ((zmax - zmin) / 10.0)[None],
             torch.where(occupied, (zmin - ground0) / 5.0, torch.zeros_like(zmin))[None],
             occupied.float()[None]]
    return torch.cat(feats).view(BEV_CHANNELS, rings, sectors)


class CircularConv(nn.Module):
    """3x3 conv, circular padding along sectors (last axis), zero padding along rings, BN, ReLU."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, bias=False)
        self.norm = nn.BatchNorm2d(c_out)

    def forward(self, x: Tensor) -> Tensor:
        x = F.pad(F.pad(x, (1, 1, 0, 0), mode='circular'), (0, 0, 1, 1))
        return F.relu(self.norm(self.conv(x)))


class PolarDescriptor(nn.Module):
    """Polar BEV -> CNN (circular along sectors) -> sector-invariant pooling -> (B, D).

    channels: widths of the CNN stages (two CircularConv each; a 2x2 max-pool between stages).
    harmonics: azimuth Fourier magnitudes pooled per channel and ring besides mean and max.
    """

    def __init__(self, rings: int = 32, sectors: int = 64, max_radius_m: float = 30.0,
                 channels: tuple[int, ...] = (16, 32, 64, 128), harmonics: int = 2,
                 global_dim: int = 256, align_stages: int = 2, coverage_scale: float = 0.75,
                 coverage_power: float = 6.0) -> None:
        super().__init__()
        self.coverage_scale, self.coverage_power = float(coverage_scale), float(coverage_power)
        down = 2 ** (len(channels) - 1)
        if rings % down or sectors % down:
            raise ConfigError(f'model.polar: rings ({rings}) and sectors ({sectors}) must be '
                              f'divisible by 2^(stages - 1) = {down}')
        if harmonics >= sectors // down // 2:
            raise ConfigError(f'model.polar.harmonics: {harmonics} >= half the pooled sectors '
                              f'({sectors // down // 2})')
        if not 1 <= align_stages <= len(channels):
            raise ConfigError(f'model.polar.align_stages: {align_stages} not in '
                              f'[1, {len(channels)}]')
        self.rings, self.sectors, self.max_radius_m = rings, sectors, float(max_radius_m)
        self.align_stages = align_stages
        self.align_shape = (channels[align_stages - 1], rings // 2 ** (align_stages - 1),
                            sectors // 2 ** (align_stages - 1))
        self.harmonics = harmonics
        layers: list[nn.Module] = []
        c_prev = BEV_CHANNELS
        for s, c in enumerate(channels):
            if s:
                layers.append(nn.MaxPool2d(2))
            layers += [CircularConv(c_prev, c), CircularConv(c, c)]
            c_prev = c
        self.cnn = nn.Sequential(*layers)
        pooled = c_prev * (rings // down) * (2 + harmonics)
        self.head = nn.Linear(pooled, global_dim)
        self.global_dim = global_dim

    @classmethod
    def from_config(cls, cfg) -> PolarDescriptor:
        return cls(cfg.rings, cfg.sectors, cfg.max_radius_m, tuple(cfg.channels),
                   cfg.harmonics, cfg.global_dim, cfg.align_stages, cfg.coverage_scale,
                   cfg.coverage_power)

    @property
    def coverage_weighted(self) -> bool:
        """Whether the alignment maps carry coverage weights (``aligned_similarity(...,
        weighted=True)`` compares them)."""
        return self.coverage_power > 0

    def bev(self, clouds: list[Tensor]) -> Tensor:
        """Clouds ((N_i, 3) float32 metres, body frame) -> (B, BEV_CHANNELS, rings, sectors)."""
        device = self.head.weight.device
        return torch.stack([polar_bev(c.detach().float().cpu(), self.rings, self.sectors,
                                      self.max_radius_m) for c in clouds]).to(device)

    def pooled(self, fmap: Tensor) -> Tensor:
        """(B, C', R', S') last CNN map -> (B, C' * R' * (2 + harmonics)) invariant features."""
        parts = [fmap.mean(-1), fmap.amax(-1)]                      # (B, C', R') each
        if self.harmonics:
            spec = torch.fft.rfft(fmap, dim=-1)[..., 1:1 + self.harmonics].abs()
            parts.append(spec / fmap.shape[-1])                     # (B, C', R', H)
        return torch.cat([p.flatten(1) for p in parts], 1)

    def forward_bev(self, bev: Tensor) -> Tensor:
        """(B, C, R, S) BEV -> (B, global_dim) float32 unit-norm descriptors."""
        return self.maps_and_descriptors(bev)[1]

    def maps_and_descriptors(self, bev: Tensor) -> tuple[Tensor, Tensor]:
        """(B, C, R, S) BEV -> (alignment maps (B, *align_shape), descriptors (B, D))."""
        cut = 3 * self.align_stages - 1     # stage s = [pool] + 2 convs; no pool before stage 1
        maps = self.cnn[:cut](bev)
        desc = F.normalize(self.head(self.pooled(self.cnn[cut:](maps))), dim=1)
        if self.coverage_weighted:
            w = sector_weights(bev, maps.shape[-1], self.coverage_scale, self.coverage_power)
            maps = F.normalize(maps.float(), dim=(1, 2)).to(maps.dtype) * w[:, None, None]
        return maps, desc

    def forward(self, clouds: list[Tensor]) -> Tensor:
        return self.forward_bev(self.bev(clouds))


def sector_weights(bev: Tensor, sectors: int, scale: float, power: float) -> Tensor:
    """(B, C, R, S_bev) BEV -> (B, sectors) float32 in [0, 1]: how well the sensor observed
    each alignment-map sector column, min(1, n / (scale * mean n)) ** power, where n = the
    cloud's points in the column's BEV sectors (all rings, from the log-count channel) and
    mean n = their mean over the columns; relative to the cloud's own density, so a sparse
    sensor's well-seen sectors count fully too."""
    counts = torch.expm1(bev[:, 0].float()).sum(1)                 # (B, S_bev)
    counts = counts.view(counts.shape[0], sectors, -1).sum(-1)     # (B, sectors)
    rel = counts / (scale * counts.mean(1, keepdim=True)).clamp_min(1e-9)
    return rel.clamp(max=1.0) ** power


def aligned_similarity(query: Tensor, cands: Tensor,
                       weighted: bool = False) -> tuple[Tensor, Tensor]:
    """Yaw-aligned comparison of polar maps (Scan Context's column-shift distance, any channels).

    query (C, R, S), cands (K, C, R, S) float32. Every sector column (C x R values) is
    L2-normalised; the similarity at shift t is the mean over the query's and candidate's
    non-empty columns of the cosine between candidate column j and query column (j + t) mod S.
    ``weighted`` (maps of a branch with ``coverage_power`` > 0, columns = unit vector x
    coverage): the mean is weighted by the product of the two columns' norms (coverages)
    instead. Returns (similarity (K,) in [-1, 1] at the best shift, best shift (K,) int64 in
    sectors: a query yaw of about -shift * 2 pi / S aligns it to the candidate). FFT over
    sectors.
    """
    S = query.shape[-1]
    q = query.flatten(0, 1)                                        # (CR, S)
    c = cands.flatten(1, 2)                                        # (K, CR, S)
    qn, cn = q.norm(dim=0), c.norm(dim=1)                          # (S,), (K, S)
    if weighted:
        qv, cv = qn, cn                       # sum_j q[j+t].c[j] is already coverage-weighted
    else:
        q = q / qn.clamp_min(1e-9)
        c = c / cn[:, None].clamp_min(1e-9)
        qv, cv = (qn > 0).float(), (cn > 0).float()
    spec = torch.fft.rfft(q, dim=-1)[None] * torch.fft.rfft(c, dim=-1).conj()
    corr = torch.fft.irfft(spec.sum(1), n=S, dim=-1)               # (K, S): sum_j q[j+t].c[j]
    both = torch.fft.irfft(torch.fft.rfft(qv)[None] * torch.fft.rfft(cv, dim=-1).conj(), n=S,
                           dim=-1)                                  # (K, S) weight of shift t
    sim = corr / (both.clamp_min(1e-6) if weighted else both.round().clamp_min(1.0))
    best = sim.max(dim=1)
    return best.values, best.indices


def polar_yaw_start(query: Tensor, cand: Tensor, weighted: bool = False) -> np.ndarray:
    """T_cand_query (4, 4) float64: the rotation about z by the yaw that aligns the query's
    polar map (C, R, S) to the candidate's (``aligned_similarity``'s best shift, -shift * 2 pi
    / S rad, so one sector of resolution), no translation. A start for ICP where the two clouds
    were taken within a few metres of each other."""
    _, shift = aligned_similarity(query.float(), cand.float()[None], weighted)
    yaw = -2.0 * math.pi * float(shift[0]) / int(query.shape[-1])
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    return T
