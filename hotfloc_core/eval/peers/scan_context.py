"""Scan Context (Kim & Kim, IROS 2018) in numpy: polar max-height descriptor + ring-key retrieval.

A descriptor is (num_rings, num_sectors) float32: the maximum point height (z, metres, above the
lowest point of the cloud) in each ring x sector bin of the body-frame x/y plane; empty bins are 0.
The ring key (num_rings,) is the per-ring mean, invariant to yaw. Retrieval ranks map entries by
the column-shift-invariant Scan Context distance (1 - mean column cosine similarity over the best
sector shift): every entry of a map with at most ``exhaustive_max`` entries (the strong form; the
ring-key pre-filter is what makes the usual Scan Context weak), else the ``num_candidates``
nearest ring keys.
"""

from __future__ import annotations

import numpy as np

from hotfloc_core.errors import InputError


def scan_context(points: np.ndarray, num_rings: int = 20, num_sectors: int = 60,
                 max_radius_m: float = 30.0) -> np.ndarray:
    """(N, 3) body-frame points (metres) -> (num_rings, num_sectors) float32 descriptor."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise InputError('scan context of an empty cloud')
    r = np.hypot(pts[:, 0], pts[:, 1])
    keep = r < max_radius_m
    pts, r = pts[keep], r[keep]
    desc = np.zeros((num_rings, num_sectors), np.float32)
    if len(pts) == 0:
        return desc
    height = pts[:, 2] - pts[:, 2].min()
    theta = np.arctan2(pts[:, 1], pts[:, 0]) + np.pi          # [0, 2 pi]
    ring = np.minimum((r / max_radius_m * num_rings).astype(np.int64), num_rings - 1)
    sector = np.minimum((theta / (2 * np.pi) * num_sectors).astype(np.int64), num_sectors - 1)
    flat = ring * num_sectors + sector
    out = np.zeros(num_rings * num_sectors)
    np.maximum.at(out, flat, height)
    return out.reshape(num_rings, num_sectors).astype(np.float32)


def ring_key(desc: np.ndarray) -> np.ndarray:
    """(..., R, S) descriptors -> (..., R) ring keys (mean over sectors)."""
    return np.asarray(desc, dtype=np.float32).mean(axis=-1)


def sc_distance(query: np.ndarray, cands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column-shift Scan Context distance.

    query: (R, S); cands: (C, R, S). Returns (distances (C,) in [0, 2], best shift (C,) int64 in
    sectors: cand column j matches query column (j + shift) mod S, i.e. yaw_query_to_cand is about
    shift * 2 pi / S).
    """
    q = np.asarray(query, dtype=np.float64)
    c = np.asarray(cands, dtype=np.float64)
    S = q.shape[1]
    shifts = (np.arange(S)[:, None] + np.arange(S)[None, :]) % S          # (shift, col)
    q_sh = q[:, shifts].transpose(1, 0, 2)                                # (S, R, S)
    qn = np.linalg.norm(q_sh, axis=1)                                     # (S, S)
    cn = np.linalg.norm(c, axis=1)                                        # (C, S)
    dots = np.einsum('arj,crj->caj', q_sh, c)                             # (C, shift, col)
    valid = (qn[None] > 0) & (cn[:, None, :] > 0)
    cos = np.where(valid, dots / np.maximum(qn[None] * cn[:, None, :], 1e-12), 0.0)
    count = valid.sum(axis=2)
    sim = np.where(count > 0, cos.sum(axis=2) / np.maximum(count, 1), 0.0)  # (C, shift)
    best = sim.argmax(axis=1)
    return 1.0 - sim[np.arange(len(c)), best], best.astype(np.int64)


SC_EXHAUSTIVE_MAX = 2000    # entries: maps up to this size are compared exhaustively
SC_MIN_CANDIDATES = 50      # ring-key candidates at least, on larger maps


class ScanContextIndex:
    """Scan Context database: Scan Context distance ranking over every entry, or over the
    ring-key nearest neighbours when the map has more than ``exhaustive_max`` entries."""

    def __init__(self, descriptors: np.ndarray, num_candidates: int = SC_MIN_CANDIDATES,
                 exhaustive_max: int = SC_EXHAUSTIVE_MAX) -> None:
        self.descriptors = np.asarray(descriptors, dtype=np.float32)   # (M, R, S)
        self.keys = ring_key(self.descriptors)                         # (M, R)
        self.num_candidates = int(num_candidates)
        self.exhaustive_max = int(exhaustive_max)

    @property
    def exhaustive(self) -> bool:
        return len(self) <= self.exhaustive_max

    def settings(self) -> str:
        """One line naming how this index searches (printed in evaluation reports)."""
        how = 'exhaustive' if self.exhaustive else \
            f'ring-key pre-filter to {self.num_candidates} candidates'
        r, s = self.descriptors.shape[1:] if self.descriptors.ndim == 3 else (0, 0)
        return f'Scan Context {r} rings x {s} sectors, {how} over {len(self)} map entries'

    def __len__(self) -> int:
        return len(self.descriptors)

    def search(self, desc: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """-> (indices (k',) int64 best first, distances (k',) float64); k' <= k."""
        if len(self) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        if self.exhaustive:
            pre = np.arange(len(self))
        else:
            n = min(max(self.num_candidates, k), len(self))
            d_key = np.linalg.norm(self.keys - ring_key(desc)[None], axis=1)
            pre = np.argsort(d_key, kind='stable')[:n]
        dist, _ = sc_distance(desc, self.descriptors[pre])
        order = np.argsort(dist, kind='stable')[:k]
        return pre[order].astype(np.int64), dist[order]
