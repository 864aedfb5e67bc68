"""Learned yaw-invariant local context features: what SpectralGV matches (``sgv``).

The octree backbone's per-octant features do not tell one tree from another (SpectralGV on them
re-ranks the validation split's top-20 to R@1 ~0.09, docs/training.md); what does is the layout
of the trees around a point. Each keypoint (an octant centroid of one pyramid level) is
described by the level-0 octant centroids of the same cloud within ``radius_m`` of it
(horizontally), binned in ``rings`` rings x height bands relative to the keypoint. Per cell: the
log count and the magnitudes of the first ``harmonics`` azimuthal Fourier coefficients (|sum
e^{i m az}| / (count + 1)); per pair of neighbouring rings and harmonic: the real and imaginary
parts of c_r conj(c_{r+1}) (their relative phase). Every input is unchanged by a yaw of the
cloud, so the features are yaw-invariant by construction, not by augmentation. A small MLP maps
them to ``dim`` L2-normalised features, trained so that the same place in two sessions matches
(train/local_context_trainer.py).

Map entries already store the level-0 centroids, so the features of a map entry are computed at
re-ranking time (memoised per entry by the re-ranker); the map format does not change.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hotfloc_core.config import LocalContextConfig


def context_inputs(kp_xyz: Tensor, ctx_xyz: Tensor, radius_m: float, rings: int,
                   band_edges_m: Tensor, harmonics: int) -> Tensor:
    """Yaw-invariant context of every keypoint -> (K, input_dim) float32.

    kp_xyz (K, 3) float32 metres, ctx_xyz (N, 3) float32 metres, same body frame (z up);
    band_edges_m (H - 1,) ascending inner edges of the height bands (metres, relative to the
    keypoint). input_dim = rings * H * (1 + harmonics) + 2 * (rings - 1) * harmonics.
    """
    k, h = int(kp_xyz.shape[0]), int(band_edges_m.numel()) + 1
    cells = rings * h
    if k == 0 or ctx_xyz.shape[0] == 0:
        return kp_xyz.new_zeros((k, input_dim(rings, h, harmonics)))
    d2 = torch.cdist(kp_xyz[:, :2], ctx_xyz[:, :2]).square_()              # (K, N) m^2
    ki, ci = torch.nonzero(d2 < radius_m * radius_m, as_tuple=True)
    rel = ctx_xyz[ci] - kp_xyz[ki]                                         # (P, 3) metres
    # the exact distance (cdist's GEMM form is only accurate to ~1e-3 m: a direction divided
    # by that error overflows the harmonics)
    r = rel[:, :2].norm(dim=1)
    ring = (r * (rings / radius_m)).long().clamp_(max=rings - 1)
    band = torch.bucketize(rel[:, 2].contiguous(), band_edges_m.to(rel))
    cell = ki * cells + ring * h + band
    count = kp_xyz.new_zeros(k * cells).index_add_(0, cell, torch.ones_like(r))
    # cos / sin of m * azimuth by the angle-addition recurrence (no atan2 / trig calls)
    inv_r = 1.0 / r.clamp(min=1e-6)
    c1, s1 = rel[:, 0] * inv_r, rel[:, 1] * inv_r
    cos_m, sin_m = [c1], [s1]
    for _ in range(harmonics - 1):
        cos_m, sin_m = cos_m + [cos_m[-1] * c1 - sin_m[-1] * s1], \
            sin_m + [sin_m[-1] * c1 + cos_m[-1] * s1]
    trig = torch.stack(cos_m[:harmonics] + sin_m[:harmonics], 1) if harmonics \
        else r.new_zeros((len(r), 0))                                     # (P, 2M)
    coef = kp_xyz.new_zeros((k * cells, 2 * harmonics)).index_add_(0, cell, trig)
    count = count.view(k, rings, h)
    coef = coef.view(k, rings, h, 2, harmonics)
    mag = coef.square().sum(3).sqrt() / (count[..., None] + 1.0)          # (K, R, H, M)
    ring_n = count.sum(2)                                                  # (K, R)
    ring_c = torch.complex(coef[:, :, :, 0].sum(2), coef[:, :, :, 1].sum(2))   # (K, R, M)
    couple = ring_c[:, :-1] * ring_c[:, 1:].conj()
    couple = couple / ((ring_n[:, :-1] + 1.0) * (ring_n[:, 1:] + 1.0))[..., None]
    return torch.cat([count.log1p().reshape(k, -1), mag.reshape(k, -1),
                      couple.real.reshape(k, -1), couple.imag.reshape(k, -1)], 1)


def input_dim(rings: int, bands: int, harmonics: int) -> int:
    return rings * bands * (1 + harmonics) + 2 * (rings - 1) * harmonics


class LocalContext(nn.Module):
    """Keypoints + their cloud's level-0 centroids -> (K, dim) L2-normalised features."""

    def __init__(self, radius_m: float = 12.0, rings: int = 8,
                 band_edges_m: tuple[float, ...] = (-4.0, -2.0, -0.5, 0.5, 2.0, 4.0, 8.0),
                 harmonics: int = 3, hidden: int = 128, dim: int = 32) -> None:
        super().__init__()
        self.radius_m, self.rings, self.harmonics = float(radius_m), int(rings), int(harmonics)
        self.register_buffer('band_edges_m', torch.tensor(sorted(band_edges_m),
                                                          dtype=torch.float32), persistent=False)
        d_in = input_dim(self.rings, len(band_edges_m) + 1, self.harmonics)
        self.norm = nn.LayerNorm(d_in)
        self.mlp = nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, hidden),
                                 nn.GELU(), nn.Linear(hidden, dim))
        self.dim = int(dim)

    @classmethod
    def from_config(cls, cfg: LocalContextConfig) -> LocalContext:
        return cls(cfg.radius_m, cfg.rings, tuple(cfg.band_edges_m), cfg.harmonics, cfg.hidden,
                   cfg.dim)

    def inputs(self, kp_xyz: Tensor, ctx_xyz: Tensor) -> Tensor:
        return context_inputs(kp_xyz, ctx_xyz, self.radius_m, self.rings, self.band_edges_m,
                              self.harmonics)

    def embed(self, inputs: Tensor) -> Tensor:
        """(K, input_dim) context inputs -> (K, dim) unit features (the learned part)."""
        return F.normalize(self.mlp(self.norm(inputs.float())), dim=-1)

    def forward(self, kp_xyz: Tensor, ctx_xyz: Tensor) -> Tensor:
        """kp_xyz (K, 3), ctx_xyz (N, 3) float32 metres, one cloud's body frame -> (K, dim)."""
        return self.embed(self.inputs(kp_xyz, ctx_xyz))

