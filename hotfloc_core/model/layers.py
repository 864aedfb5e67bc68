"""Building blocks of the octree transformer (plain PyTorch, CPU-friendly, device-agnostic).

Token tensors are (P, C) float32 rows in a level's padded window layout (see
``hotfloc_core.octree.LevelLayout``); windowed tensors are (W, T, C).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.nn.functional as F
from torch import Tensor, nn


@contextmanager
def eval_mode(module: nn.Module) -> Iterator[None]:
    """Run the block with ``module`` in eval mode and restore its training flag afterwards.

    A module already in eval mode is left alone: ``Module.eval()`` / ``train()`` walk every
    submodule, ~0.5 ms each on the registration head, twice per registration."""
    if not module.training:
        yield
        return
    module.eval()
    try:
        yield
    finally:
        module.train(True)


def init_linear(module: nn.Module) -> None:
    """Truncated-normal(0.02) weights and zero biases for every Linear, unit LayerNorms."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.trunc_normal_(m.weight, std=0.02)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class DropPath(nn.Module):
    """Stochastic depth on a residual branch: drops the branch for a random subset of clouds.

    ``forward(x (R, ...), batch (R,) int64 or None)``: the same decision applies to all rows of
    one cloud (or to the whole tensor when batch is None).
    """

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = float(p)

    def forward(self, x: Tensor, batch: Tensor | None = None,
                batch_size: int = 1) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = (torch.rand(batch_size, device=x.device) >= self.p).to(x.dtype) / (1 - self.p)
        if batch is None:
            return x * keep[0]
        return x * keep[batch].view(-1, *([1] * (x.ndim - 1)))


class Mlp(nn.Module):
    """Linear(C -> ratio C) + GELU + Linear(-> C)."""

    def __init__(self, dim: int, ratio: float, out_dim: int | None = None) -> None:
        super().__init__()
        hidden = max(1, int(round(dim * ratio)))
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out_dim or dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


def _opposite_taps(taps: int) -> list[int]:
    """Index of the negated offset of every stencil slot (OFFSETS_7 / OFFSETS_27 order)."""
    from hotfloc_core.octree import OFFSETS_7, OFFSETS_27

    offsets = {7: OFFSETS_7, 27: OFFSETS_27}[taps].tolist()
    return [offsets.index([-a for a in o]) for o in offsets]


def _dw_gather_sum(x: Tensor, rows: tuple[Tensor, ...], weights: tuple[Tensor, ...]) -> Tensor:
    out = x.index_select(0, rows[0]) * weights[0]
    for w, r in zip(weights[1:], rows[1:]):
        out.addcmul_(x.index_select(0, r), w)
    return out


class _SymmetricDWConv(torch.autograd.Function):
    """Depth-wise conv whose backward is another gather (no scatter): the neighbour relation
    of an octree stencil is symmetric, so the input gradient is the conv of the output gradient
    with each tap's weight moved to the opposite tap. Requires: every empty neighbour points at
    the last row (the sink), whose input is zero, and padded rows point only at the sink."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, neighbours: Tensor, opposite: list[int]
                ) -> Tensor:
        ctx.save_for_backward(x, weight, neighbours)
        ctx.opposite = opposite
        return _dw_gather_sum(x, neighbours.unbind(0), weight.unbind(0))

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        x, weight, neighbours = ctx.saved_tensors
        g = grad_out.clone()
        g[-1] = 0  # the sink stands for empty neighbours: nothing flows back through it
        grad_x = grad_w = None
        rows = [neighbours[k] for k in ctx.opposite]  # row i -> the row whose tap k is i
        if ctx.needs_input_grad[0]:
            grad_x = _dw_gather_sum(g, tuple(rows), weight.unbind(0))
        if ctx.needs_input_grad[1]:
            # sum_i g[i] x[nbr_k(i)] = sum_j x[j] g[nbr_opposite(k)(j)]
            grad_w = torch.stack([(g.index_select(0, r) * x).sum(0) for r in rows])
        return grad_x, grad_w, None, None


class OctreeDWConv(nn.Module):
    """Depth-wise octree conv over a neighbour table (gather-accumulate, no bias).

    weight: (taps, C). ``forward(x (P, C), neighbours (taps, P) int64)``: empty neighbours and
    padding rows must point at the last row (the sink), and the caller zeroes the input rows
    of padding (``x * valid``), so the sink contributes nothing.
    """

    def __init__(self, channels: int, taps: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.randn(taps, channels) * (1.0 / taps))
        self.opposite = _opposite_taps(taps)

    def forward(self, x: Tensor, neighbours: Tensor) -> Tensor:
        if torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad):
            return _SymmetricDWConv.apply(x, self.weight, neighbours, self.opposite)
        return _dw_gather_sum(x, neighbours.unbind(0), self.weight.unbind(0))


class ConditionalPosEnc(nn.Module):
    """CPE: x + LN(DWConv(x * valid)) over the octree neighbourhood, on padded rows (P, C)."""

    def __init__(self, channels: int, taps: int) -> None:
        super().__init__()
        self.conv = OctreeDWConv(channels, taps)
        self.norm = nn.LayerNorm(channels)

    def forward(self, x: Tensor, neighbours: Tensor, valid: Tensor) -> Tensor:
        """x (P, C); neighbours (taps, P); valid (P, 1) float 1 on real rows, 0 on padding."""
        return x + self.norm(self.conv(x * valid, neighbours))


class OctreeDownsample(nn.Module):
    """Stride-2 2x2x2 octree conv: children -> parents, then LayerNorm (and GELU if ``act``).

    ``forward(x (K_fine, Cin), target (K_fine,) int64 = parent_row * 8 + child_slot, num_out)``
    -> (num_out, Cout). Empty children contribute zero.
    """

    def __init__(self, in_dim: int, out_dim: int, bias: bool = True, act: bool = False) -> None:
        super().__init__()
        self.linear = nn.Linear(8 * in_dim, out_dim, bias=bias)
        self.norm = nn.LayerNorm(out_dim)
        self.act = act

    def forward(self, x: Tensor, target: Tensor, num_out: int) -> Tensor:
        buf = x.new_zeros(num_out * 8, x.shape[1])
        buf.index_copy_(0, target, x)  # in place on a fresh buffer: no clone
        out = self.norm(self.linear(buf.view(num_out, 8 * x.shape[1])))
        return F.gelu(out) if self.act else out


class WindowAttention(nn.Module):
    """Multi-head self-attention inside windows: (W, T, C) with a (W, 1, 1, T) bool key mask."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, mask: Tensor | None) -> Tensor:
        W, T, C = x.shape
        qkv = self.qkv(x).view(W, T, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(W, T, C))


class TransformerBlock(nn.Module):
    """Pre-LN windowed transformer block: x + Attn(LN(x)); x + MLP(LN(x)), on (W, T, C)."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, drop_path: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, heads)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, mlp_ratio)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: Tensor, mask: Tensor | None, window_batch: Tensor,
                batch_size: int) -> Tensor:
        """x: (W, T, C); window_batch (W,) cloud of each window (for stochastic depth)."""
        x = x + self.drop_path(self.attn(self.norm1(x), mask), window_batch, batch_size)
        return x + self.drop_path(self.mlp(self.norm2(x)), window_batch, batch_size)
