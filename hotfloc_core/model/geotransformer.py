"""Geometric Transformer on the coarse level (GeoTransformer, Qin et al. 2022), one cloud pair.

Self blocks use geometric structure embeddings (pairwise distance + triplet angle, sinusoidal) as
relative position terms; cross blocks are plain multi-head attention between the two clouds
(query cloud updated first, then the candidate attends to the updated query). Post-LayerNorm.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from hotfloc_core.errors import ConfigError

BLOCK_TYPES = ('self', 'cross')
BINS_PER_UNIT = 100  # embedding table resolution (per unit of d / sigma_d, angle / sigma_a)
_EXACT = 'donot_use_mm_for_euclid_dist'  # cdist without the cancellation-prone matmul trick


def sinusoidal_embedding(x: torch.Tensor, dim: int) -> torch.Tensor:
    """(…) float -> (…, dim) with [sin, cos] interleaved per frequency 10000^(-2m/dim)."""
    m = torch.arange(0, dim, 2, dtype=torch.float32, device=x.device)
    freqs = torch.exp(-m * (math.log(10000.0) / dim))
    angles = x.to(torch.float32)[..., None] * freqs
    return torch.stack([torch.sin(angles), torch.cos(angles)], dim=-1).flatten(-2)


class GeometricStructureEmbedding(nn.Module):
    """xyz (N, 3) metres -> (N, N, dim) embedding of distances and angles between nodes."""

    def __init__(self, dim: int, sigma_d_m: float, sigma_a_deg: float, angle_k: int) -> None:
        super().__init__()
        self.dim, self.sigma_d, self.sigma_a, self.angle_k = dim, sigma_d_m, sigma_a_deg, angle_k
        self.proj_d = nn.Linear(dim, dim)
        self.proj_a = nn.Linear(dim, dim)

    def _table(self, index: torch.Tensor, proj: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
        """(bins, table): proj(sinusoid(.)) tabulated every 1/BINS_PER_UNIT up to index.max()
        (phase error < 1e-2 rad; the table keeps the projection differentiable)."""
        top = float(index.detach().max()) if index.numel() else 0.0
        grid = torch.arange(int(math.ceil(top * BINS_PER_UNIT)) + 2, device=index.device)
        table = proj(sinusoidal_embedding(grid.float() / BINS_PER_UNIT, self.dim))
        return (index * BINS_PER_UNIT).round().long(), table

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        xyz = xyz.to(torch.float32)
        n = len(xyz)
        dist = torch.cdist(xyz, xyz, compute_mode=_EXACT)  # (N, N)
        bins, table = self._table(dist / self.sigma_d, self.proj_d)
        emb = _rows(table, bins.reshape(-1))  # (N * N, dim)
        k = min(self.angle_k, n - 1)
        if k > 0:
            knn = dist.topk(k + 1, dim=1, largest=False).indices[:, 1:]  # (N, k)
            ref = xyz[knn] - xyz[:, None]  # (N, k, 3) to the k nearest neighbours
            anc = xyz[None, :] - xyz[:, None]  # (N, N, 3) x_j - x_i
            ref_b, anc_b = ref[:, None], anc[:, :, None]  # (N, 1, k, 3), (N, N, 1, 3)
            sin = torch.linalg.cross(ref_b.expand(-1, n, -1, -1),
                                     anc_b.expand(-1, -1, k, -1)).norm(dim=-1)
            cos = (ref_b * anc_b).sum(-1)
            angle_deg = torch.rad2deg(torch.atan2(sin, cos))  # (N, N, k)
            bins, table = self._table(angle_deg / self.sigma_a, self.proj_a)
            bins = bins.reshape(n * n, k).t().contiguous()  # (k, N * N)
            a_emb = _rows(table, bins[0])
            # running max over the k triplets: no (N, N, k, dim) tensor; in place without
            # autograd (fresh N * N * dim buffers cost as much as the gathers themselves)
            inplace = not torch.is_grad_enabled()
            rows = torch.empty_like(a_emb) if inplace and k > 1 else None
            for j in range(1, k):
                b = _rows(table, bins[j], rows)
                a_emb = torch.maximum(a_emb, b, out=a_emb) if inplace else torch.maximum(a_emb, b)
            emb = emb.add_(a_emb) if inplace else emb + a_emb
        return emb.view(n, n, -1)


def _rows(table: torch.Tensor, index: torch.Tensor, out: torch.Tensor | None = None
          ) -> torch.Tensor:
    """table[index] for a 1-D index: (len(index), dim) rows. ``index_select`` instead of
    ``embedding`` (~3x faster on one thread for these N * N-row gathers); ``out`` only without
    autograd (training differentiates through the table)."""
    if out is None:
        return torch.index_select(table, 0, index)
    return torch.index_select(table, 0, index, out=out)


class _FeedForward(nn.Module):
    def __init__(self, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, 2 * dim), nn.ReLU(), nn.Linear(2 * dim, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(x + self.net(x))


class GeometricSelfAttention(nn.Module):
    """Self attention with relative geometric embedding: logits q_i.(k_j + W_p r_ij)/sqrt(d_h)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.h, self.dh = num_heads, dim // num_heads
        self.q, self.k, self.v = (nn.Linear(dim, dim) for _ in range(3))
        self.p = nn.Linear(dim, dim, bias=False)  # its bias would cancel in the softmax
        self.out = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.ffn = _FeedForward(dim)

    def forward(self, x: torch.Tensor, geo: torch.Tensor) -> torch.Tensor:
        """x (N, dim), geo (N, N, dim) -> (N, dim)."""
        N = x.shape[0]
        q = self.q(x).view(N, self.h, self.dh)
        k = self.k(x).view(N, self.h, self.dh)
        v = self.v(x).view(N, self.h, self.dh)
        # q_i . (W_p r_ij + b_p) = (W_p^T q_i) . r_ij + const_i; the constant cancels in the
        # softmax, so project q into the embedding space instead of projecting N^2 embeddings.
        q_geo = torch.einsum('ihd,hdc->ihc', q, self.p.weight.view(self.h, self.dh, -1))
        # (W_p^T q_i) . r_ij as one bmm over i on a transposed view of geo (the einsum's
        # route copied the (N, N, dim) embedding first; same products, same values).
        geo_logits = torch.bmm(q_geo, geo.transpose(1, 2)).transpose(0, 1)  # (h, N, N)
        logits = torch.einsum('ihd,jhd->hij', q, k) + geo_logits
        attn = torch.softmax(logits / math.sqrt(self.dh), dim=-1)
        o = torch.einsum('hij,jhd->ihd', attn, v).reshape(N, -1)
        return self.ffn(self.norm(x + self.out(o)))


class CrossAttention(nn.Module):
    """Plain multi-head attention from ``x`` (N, dim) to ``memory`` (M, dim)."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.norm = nn.LayerNorm(dim)
        self.ffn = _FeedForward(dim)

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        o, _ = self.attn(x[None], memory[None], memory[None], need_weights=False)
        return self.ffn(self.norm(x + o[0]))


class GeometricTransformer(nn.Module):
    """in_dim -> hidden -> blocks -> out_dim, per-node L2 normalised output."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int, num_heads: int,
                 blocks: list[str], sigma_d_m: float, sigma_a_deg: float, angle_k: int) -> None:
        super().__init__()
        if hidden_dim % num_heads:
            raise ConfigError(f'registration.num_heads: {num_heads} does not divide '
                              f'hidden_dim {hidden_dim}')
        bad = [b for b in blocks if b not in BLOCK_TYPES]
        if bad:
            raise ConfigError(f'registration.blocks: {bad} not in {list(BLOCK_TYPES)}')
        self.blocks = list(blocks)
        self.embedding = GeometricStructureEmbedding(hidden_dim, sigma_d_m, sigma_a_deg, angle_k)
        self.in_proj = nn.Linear(in_dim, hidden_dim)
        self.layers = nn.ModuleList(
            GeometricSelfAttention(hidden_dim, num_heads) if b == 'self'
            else CrossAttention(hidden_dim, num_heads) for b in self.blocks)
        self.out_proj = nn.Linear(hidden_dim, out_dim)

    def prefix(self, xyz: torch.Tensor, feats: torch.Tensor
               ) -> tuple[torch.Tensor | None, torch.Tensor, int]:
        """One cloud's part that sees only that cloud: (geometric embedding (N, N, hidden) or
        None, features after in_proj and the leading self blocks (N, hidden), number of leading
        self blocks applied). A query registered against several candidates needs it once."""
        geo = self.embedding(xyz) if 'self' in self.blocks else None
        x = self.in_proj(feats)
        n = 0
        for kind, layer in zip(self.blocks, self.layers):
            if kind != 'self':
                break
            x = layer(x, geo)
            n += 1
        return geo, x, n

    def forward(self, xyz_q: torch.Tensor, feats_q: torch.Tensor | None, xyz_p: torch.Tensor,
                feats_p: torch.Tensor | None, prefix_q: tuple | None = None,
                prefix_p: tuple | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (N, 3) metres in each cloud's body frame, feats (N, in_dim) -> (N, out_dim) unit.

        ``prefix_q`` / ``prefix_p``: ``prefix(xyz, feats)`` computed earlier (that cloud's feats
        are then unused)."""
        geo_q, q, start = prefix_q if prefix_q is not None else self.prefix(xyz_q, feats_q)
        geo_p, p, _ = prefix_p if prefix_p is not None else self.prefix(xyz_p, feats_p)
        for kind, layer in list(zip(self.blocks, self.layers))[start:]:
            if kind == 'self':
                q, p = layer(q, geo_q), layer(p, geo_p)
            else:
                q = layer(q, p)
                p = layer(p, q)
        q = nn.functional.normalize(self.out_proj(q), dim=1)
        p = nn.functional.normalize(self.out_proj(p), dim=1)
        return q, p
