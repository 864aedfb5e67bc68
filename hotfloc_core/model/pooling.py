"""Pyramid attention pooling: pyramid-level local features -> (B, D) unit global descriptor.

Per pooled level j: k_j learnable queries attend over that cloud's tokens (keys = values = the
level's features), Linear C_j -> D; the (sum k_j, D) token set goes through a residual MLP mixer,
then a Linear over tokens (sum k -> sum k / 4) and over channels (D -> D / (sum k / 4)), flattened
and L2-normalised.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from hotfloc_core.errors import ConfigError
from hotfloc_core.model.layers import init_linear


def to_dense(x: Tensor, batch: Tensor, batch_size: int) -> tuple[Tensor, Tensor]:
    """(K, C) rows sorted by ``batch`` -> (B, Nmax, C) zero-padded and (B, Nmax) bool valid."""
    counts = torch.bincount(batch, minlength=batch_size)
    nmax = int(counts.max())
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(batch.shape[0], device=x.device) - start[batch]
    slot = batch * nmax + rank
    dense = x.new_zeros(batch_size * nmax, x.shape[1]).index_copy(0, slot, x)
    valid = torch.zeros(batch_size * nmax, dtype=torch.bool, device=x.device)
    valid[slot] = True
    return dense.view(batch_size, nmax, -1), valid.view(batch_size, nmax)


class MixerBlock(nn.Module):
    """x + Linear(GELU(Linear(LN(x)))) with hidden width = width."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, dim)
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fc2(F.gelu(self.fc1(self.norm(x))))


class PyramidAttnPool(nn.Module):
    """``forward(feats: list[(K_j, C_j)], batches: list[(K_j,) int64], batch_size) -> (B, D)``.

    Pools the levels it is given (the caller passes the pyramid levels, coarse end of the list).
    """

    def __init__(self, level_dims: list[int], pooled_tokens: list[int], global_dim: int = 256,
                 mixer_depth: int = 4) -> None:
        super().__init__()
        if len(level_dims) != len(pooled_tokens):
            raise ConfigError(f'pooling.pooled_tokens: one entry per pooled level '
                              f'({len(level_dims)}), got {len(pooled_tokens)}')
        total = sum(pooled_tokens)
        out_tokens = max(1, total // 4)
        if global_dim % out_tokens:
            raise ConfigError(f'pooling.global_dim: {global_dim} is not divisible by '
                              f'sum(pooled_tokens) / 4 = {out_tokens}')
        self.global_dim = global_dim
        self.queries = nn.ParameterList(nn.Parameter(torch.randn(k, c))
                                        for k, c in zip(pooled_tokens, level_dims))
        self.level_proj = nn.ModuleList(nn.Identity() if c == global_dim
                                        else nn.Linear(c, global_dim) for c in level_dims)
        self.mixer = nn.Sequential(*[MixerBlock(global_dim) for _ in range(mixer_depth)])
        self.token_proj = nn.Linear(total, out_tokens)
        self.channel_proj = nn.Linear(global_dim, global_dim // out_tokens)
        init_linear(self)

    @classmethod
    def from_config(cls, cfg, level_dims: list[int]) -> PyramidAttnPool:
        """From a ``PoolingConfig``; ``level_dims`` = widths of the pooled (coarsest) levels."""
        dims = list(level_dims)[-len(cfg.pooled_tokens):]
        return cls(dims, list(cfg.pooled_tokens), cfg.global_dim, cfg.mixer_depth)

    @property
    def num_pooled_levels(self) -> int:
        return len(self.queries)

    def forward(self, feats: list[Tensor], batches: list[Tensor], batch_size: int) -> Tensor:
        feats = feats[-self.num_pooled_levels:]
        batches = batches[-self.num_pooled_levels:]
        tokens = []
        for q, proj, x, b in zip(self.queries, self.level_proj, feats, batches):
            dense, valid = to_dense(x, b, batch_size)  # (B, N, C), (B, N)
            logits = torch.einsum('kc,bnc->bkn', q, dense) / dense.shape[-1] ** 0.5
            logits = logits.masked_fill(~valid[:, None, :], float('-inf'))
            tokens.append(proj(torch.softmax(logits, -1) @ dense))  # (B, k, D)
        t = self.mixer(torch.cat(tokens, 1))  # (B, sum k, D)
        t = self.token_proj(t.transpose(1, 2)).transpose(1, 2)  # (B, sum k / 4, D)
        desc = self.channel_proj(t).flatten(1)
        return F.normalize(desc, dim=1)
