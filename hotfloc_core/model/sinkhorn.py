"""Log-domain Sinkhorn optimal transport with a learnable dustbin (SuperGlue style).

Used by the registration head to turn a patch-pair cost matrix into a soft assignment. Works on any
device; every tensor stays on the device of ``scores``.
"""

from __future__ import annotations

import torch
from torch import nn

_NEG = -1e12  # log-weight of masked entries (finite so that logsumexp never sees all -inf)


def log_sinkhorn(scores: torch.Tensor, alpha: torch.Tensor, row_mask: torch.Tensor | None = None,
                 col_mask: torch.Tensor | None = None, iterations: int = 50,
                 log_domain: bool = False) -> torch.Tensor:
    """Log-domain Sinkhorn on a batch of score matrices augmented with a dustbin row and column.

    scores: (B, M, N) float similarity (higher = more likely match).
    alpha: scalar tensor, the dustbin score (learnable in ``LearnableSinkhorn``).
    row_mask: (B, M) bool, True for real rows (default all True); col_mask: (B, N) likewise.
    Returns (B, M + 1, N + 1) log assignment, shifted so that each valid real row (and column) of
    ``exp(result)`` sums to ~1 including its dustbin entry; masked rows/columns hold ~-1e12.
    The iterations run as float32 (or, for widely spread scores, float64) matrix scaling unless
    ``log_domain`` (or scores so spread that the scaling would underflow), which runs them as
    log-sum-exp (slower, same fixed point).
    """
    B, M, N = scores.shape
    dev, dt = scores.device, scores.dtype
    if row_mask is None:
        row_mask = torch.ones(B, M, dtype=torch.bool, device=dev)
    if col_mask is None:
        col_mask = torch.ones(B, N, dtype=torch.bool, device=dev)
    ones_b = torch.ones(B, 1, dtype=torch.bool, device=dev)
    rows = torch.cat([row_mask, ones_b], dim=1)  # (B, M + 1)
    cols = torch.cat([col_mask, ones_b], dim=1)  # (B, N + 1)

    a = alpha.to(dt).reshape(1, 1, 1)
    padded = torch.cat([scores, a.expand(B, M, 1)], dim=2)
    padded = torch.cat([padded, a.expand(B, 1, N + 1)], dim=1)
    invalid = ~(rows[:, :, None] & cols[:, None, :])  # (B, M + 1, N + 1)
    padded = padded.masked_fill_(invalid, _NEG)         # in place: padded is cat's fresh output

    m = row_mask.to(dt).sum(1).clamp(min=1.0)  # (B,) valid rows
    n = col_mask.to(dt).sum(1).clamp(min=1.0)  # (B,) valid columns
    norm = -torch.log(m + n)  # (B,)
    log_mu = torch.cat([norm[:, None].expand(B, M), (torch.log(n) + norm)[:, None]], dim=1)
    log_nu = torch.cat([norm[:, None].expand(B, N), (torch.log(m) + norm)[:, None]], dim=1)
    log_mu = log_mu.masked_fill(~rows, _NEG)
    log_nu = log_nu.masked_fill(~cols, _NEG)

    if not log_domain:
        # float32 scaling when no valid row / column of K comes near float32's range (score
        # spread < ~69), else float64 (spread < ~700), else the log domain below.
        for dtype, floor in ((torch.float32, 1e-30), (torch.float64, None)):
            fast = _scaling_sinkhorn(padded, log_mu, log_nu, rows, cols, iterations, dtype,
                                     floor, invalid)
            if fast is not None:
                return fast - norm[:, None, None]
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iterations):
        u = log_mu - torch.logsumexp(padded + v[:, None, :], dim=2)
        v = log_nu - torch.logsumexp(padded + u[:, :, None], dim=1)
    return padded + u[:, :, None] + v[:, None, :] - norm[:, None, None]


def _scaling_sinkhorn(padded: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                      rows: torch.Tensor, cols: torch.Tensor, iterations: int,
                      dtype: torch.dtype = torch.float64,
                      floor: float | None = None,
                      invalid: torch.Tensor | None = None) -> torch.Tensor | None:
    """Same iterations as the log domain, as matrix scaling (u = mu / K v, v = nu / K^T u) in
    ``dtype`` with K = exp(scores - max) per batch: ~5-8x faster on CPU. Returns None (caller
    falls back) when the largest entry of a valid row or column of K is not above ``floor``
    (default: the dtype's smallest normal; float32 callers pass a margin so that u, v stay
    finite). ``invalid``: ~(rows x cols) when the caller has it."""
    if invalid is None:
        invalid = ~(rows[:, :, None] & cols[:, None, :])
    z = padded.to(dtype)
    # Masked entries hold _NEG and the dustbin corner is always valid: the plain max is the
    # max over valid entries. They are zeroed before the exp (exp of ~-1e12 takes the slow,
    # out-of-range path of the vectorised exp: ~6x the cost) and after it (K = 0 there).
    shift = z.amax((1, 2), keepdim=True)
    K = torch.exp((z - shift).masked_fill_(invalid, 0.0))
    K = K.masked_fill_(invalid, 0.0) if not K.requires_grad else K.masked_fill(invalid, 0.0)
    tiny = torch.finfo(dtype).tiny
    floor = tiny if floor is None else floor
    row_ok = (K.amax(2) > floor) | ~rows
    col_ok = (K.amax(1) > floor) | ~cols
    if not bool(row_ok.all() and col_ok.all()):
        return None
    mu = torch.exp(log_mu.to(dtype)) * rows
    nu = torch.exp(log_nu.to(dtype)) * cols
    v = cols.to(dtype)
    u = rows.to(dtype)
    # Without autograd, stop once the scalings have converged (checked every 5 iterations: the
    # relative change of v below 1e-6, float32 round-off). On registration patches this happens
    # after ~15-20 of the 50 iterations, and the assignment then equals the full run's to ~1e-6.
    early = not (torch.is_grad_enabled() and K.requires_grad)
    # K v and K^T u as row-vector products (v^T K^T, u^T K) on contiguous K^T / K: on CPU
    # 3-6x faster than the batched matrix-vector products (same values to float rounding).
    Kt = K.transpose(1, 2).contiguous()
    for it in range(iterations):
        u = mu / torch.bmm(v[:, None, :], Kt)[:, 0].clamp(min=tiny)
        v_new = nu / torch.bmm(u[:, None, :], K)[:, 0].clamp(min=tiny)
        if early and it % 5 == 4 and bool(
                ((v_new - v).abs() <= 1e-6 * v_new.abs().clamp(min=tiny)).all()):
            v = v_new
            break
        v = v_new
    log_u = torch.log(u.clamp(min=tiny))
    log_v = torch.log(v.clamp(min=tiny))
    return (z - shift + log_u[:, :, None] + log_v[:, None, :]).to(padded.dtype)


class LearnableSinkhorn(nn.Module):
    """Sinkhorn with one learnable dustbin score ``alpha`` (init 1.0) for the whole model."""

    def __init__(self, iterations: int = 50, alpha_init: float = 1.0) -> None:
        super().__init__()
        self.iterations = int(iterations)
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))

    def forward(self, scores: torch.Tensor, row_mask: torch.Tensor | None = None,
                col_mask: torch.Tensor | None = None) -> torch.Tensor:
        """(B, M, N) scores -> (B, M + 1, N + 1) log assignment (see ``log_sinkhorn``)."""
        return log_sinkhorn(scores, self.alpha, row_mask, col_mask, self.iterations)
