"""Learnable Multi-Scale Geometric Verification (MSGV) re-ranking head.

For every pyramid level s (fine -> coarse) the query and each of the k candidates are matched by
cosine similarity of MLP-projected local features; the lambda_s query points with the best
matches form correspondences whose pairwise length consistency (sigma_d) gives a matrix M_s. Its
leading eigenvector (power iteration), sorted and min-max normalised, plus the spectral score
v^T M v / n of every level feed an MLP that outputs the fitness beta in [0, 1]. The feature
MLPs are residual (zero-init MLP + orthogonal linear skip) and the head adds a learnable
gain * (mean spectral score - offset) prior, so an untrained MSGV ranks like multi-scale SGV.

Beyond the reference (where only the output MLP learns), ``soft_matching`` makes the score
differentiable in the features: each correspondence carries its feature similarity
c_i = (1 + cos_i) / 2 in [0, 1], which scales the consistency matrix (m_ij * c_i * c_j), so BCE
on beta trains the per-level feature MLPs (and the backbone) to make geometrically consistent
matches similar and inconsistent ones dissimilar. Positions stay those of the hard best match:
a straight-through softmax-weighted position was tried and made training worse
(docs/performance.md, re-ranking ablation). With ``soft_matching=False`` c_i = 1, as in the
reference.

At inference (no autograd, eval mode) the candidate side of every level (capped points and
unit projected features, which depend only on the map entry and the weights) is memoised per
LevelFeatures object: the localiser's candidate cache hands out the same objects for the same
map entries, so consecutive queries re-use them (identical values, row by row).
"""

from __future__ import annotations

import logging
import threading

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.weak import WeakIdKeyDictionary

from hotfloc_core.config import MSGVConfig
from hotfloc_core.errors import ModelError
from hotfloc_core.rerank.spectral import (
    capped_concat,
    consistency_matrix,
    coordinate_subset,
    leading_eigenvector,
    sorted_minmax,
    spectral_score,
)
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)

# Guards every MSGV's candidate memo (lookups and stores only; the MLP runs outside it).
_MEMO_LOCK = threading.Lock()


class FeatureMLP(nn.Module):
    """Per-level feature projection (N, C) -> (N, D): MLP(C -> rC -> D, GELU) + linear skip.

    The MLP's output layer starts at zero and the skip at a (semi-)orthogonal projection, so an
    untrained MSGV matches on (a norm- and angle-preserving projection of) the raw backbone
    features instead of on randomly mixed ones; training then learns the residual.
    """

    def __init__(self, in_dim: int, out_dim: int, ratio: float = 1.0):
        super().__init__()
        hidden = max(1, int(round(ratio * in_dim)))
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(),
                                 nn.Linear(hidden, out_dim))
        nn.init.zeros_(self.mlp[2].weight)
        nn.init.zeros_(self.mlp[2].bias)
        self.skip = nn.Linear(in_dim, out_dim, bias=False)
        nn.init.orthogonal_(self.skip.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mlp(x) + self.skip(x)


class FitnessMLP(nn.Module):
    """Learned head: (k, in_dim) concatenated eigenvectors (+ S scores last) -> logits (k,).

    With spectral scores it starts as the monotone prior gain * (mean score - offset) (learnable
    gain and offset, output layer of the MLP zero-initialised) and the MLP learns a residual on
    top: a short CPU training then refines multi-scale SGV instead of starting from chance.
    """

    def __init__(self, in_dim: int, hidden: int, num_scores: int = 0):
        super().__init__()
        self.num_scores = num_scores
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, 1))
        if num_scores:
            nn.init.zeros_(self.mlp[2].weight)
            nn.init.zeros_(self.mlp[2].bias)
            self.score_gain = nn.Parameter(torch.tensor(10.0))
            self.score_offset = nn.Parameter(torch.tensor(0.2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.mlp(x)[:, 0]
        if self.num_scores:
            mean_score = x[:, -self.num_scores:].mean(1)
            out = out + self.score_gain * (mean_score - self.score_offset)
        return out


class MeanSpectralScoreHead(nn.Module):
    """Fixed, monotone head: logit of the mean per-level spectral score (no parameters)."""

    def __init__(self, num_levels: int):
        super().__init__()
        self.num_levels = num_levels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (k, sum(lambda_s) + S) with the S spectral scores last -> logits (k,)."""
        score = x[:, -self.num_levels:].mean(1)
        return torch.logit(score.clamp(1e-6, 1.0 - 1e-6))


class PolarFusion(nn.Module):
    """Fused re-rank logit of (MSGV logit, yaw-aligned polar similarity, retrieval score).

    One linear layer, initialised to rank by the polar similarity alone (10 * sim - 5); the
    polar stage of `hotfloc train` fits it on training-world retrieval lists
    (train/fusion.py), so MSGV keeps its geometric evidence where it adds to the polar one.
    """

    INPUTS = ('msgv_logit', 'polar_similarity', 'retrieval_score')

    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(len(self.INPUTS), 1)
        with torch.no_grad():
            self.linear.weight.copy_(torch.tensor([[0.0, 10.0, 0.0]]))
            self.linear.bias.fill_(-5.0)

    def forward(self, msgv_logit: torch.Tensor, polar_sim: torch.Tensor,
                retrieval: torch.Tensor) -> torch.Tensor:
        """(k,) each -> (k,) fused logits."""
        x = torch.stack([msgv_logit.float(), polar_sim.float(), retrieval.float()], 1)
        return self.linear(x)[:, 0]


class MSGV(nn.Module):
    """Multi-scale geometric verification: fitness (k,) of k candidates against one query."""

    def __init__(self, level_dims: list[int], num_correspondences: list[int],
                 sigma_d_m: list[float], feat_dim: int = 32, power_iterations: int = 5,
                 max_points_per_level: int = 512, soft_matching: bool = True,
                 use_spectral_score: bool = True, output_mlp_ratio: float = 0.5,
                 candidate_chunk: int = 4, feat_mlp_ratio: float = 1.0,
                 polar_fusion: bool = False):
        super().__init__()
        if len(sigma_d_m) != len(num_correspondences):
            raise ModelError(f'MSGV: {len(sigma_d_m)} sigma_d_m for '
                             f'{len(num_correspondences)} levels')
        if len(level_dims) < len(num_correspondences):
            raise ModelError(f'MSGV: {len(num_correspondences)} levels configured but the '
                             f'backbone gives only {len(level_dims)}')
        self.num_levels = len(num_correspondences)
        self.num_correspondences = [int(n) for n in num_correspondences]
        self.sigma_d_m = [float(s) for s in sigma_d_m]
        self.power_iterations = int(power_iterations)
        self.max_points_per_level = int(max_points_per_level)
        self.soft_matching = bool(soft_matching)
        self.use_spectral_score = bool(use_spectral_score)
        self.candidate_chunk = max(1, int(candidate_chunk))
        self.feature_mlps = nn.ModuleList(
            FeatureMLP(level_dims[s], feat_dim, feat_mlp_ratio) for s in range(self.num_levels))
        in_dim = sum(self.num_correspondences) + (self.num_levels if use_spectral_score else 0)
        hidden = max(1, int(round(in_dim * output_mlp_ratio)))
        self.head: nn.Module = FitnessMLP(in_dim, hidden,
                                          self.num_levels if use_spectral_score else 0)
        self.fusion = PolarFusion() if polar_fusion else None

    @classmethod
    def from_config(cls, cfg: MSGVConfig, level_dims: list[int], polar: bool = False) -> MSGV:
        """``polar``: the network has the polar branch (``cfg.polar_fusion`` then applies)."""
        polar_fusion = bool(cfg.polar_fusion and polar)
        return cls(level_dims, cfg.num_correspondences, cfg.sigma_d_m, cfg.feat_dim,
                   cfg.power_iterations, cfg.max_points_per_level, cfg.soft_matching,
                   cfg.use_spectral_score, cfg.output_mlp_ratio, cfg.candidate_chunk,
                   cfg.feat_mlp_ratio, polar_fusion)

    @classmethod
    def fixed_identity(cls, num_correspondences: list[int], sigma_d_m: list[float],
                       power_iterations: int = 5, max_points_per_level: int = 512,
                       soft_matching: bool = False) -> MSGV:
        """MSGV with identity feature projections and the monotone mean-spectral-score head.

        No learned parameters: beta = mean over levels of v^T M v / n (multi-scale SGV). Any
        feature dimension is accepted.
        """
        levels = len(num_correspondences)
        msgv = cls([1] * levels, num_correspondences, sigma_d_m, 1, power_iterations,
                   max_points_per_level, soft_matching, True, 0.5)
        msgv.feature_mlps = nn.ModuleList(nn.Identity() for _ in range(levels))
        msgv.head = MeanSpectralScoreHead(levels)
        return msgv

    def forward(self, query: list[LevelFeatures],
                candidates: list[list[LevelFeatures]]) -> torch.Tensor:
        """Fitness (k,) float32 in [0, 1] of each candidate (higher = more consistent).

        query: S' >= S LevelFeatures of one cloud, fine -> coarse (the finest S are used).
        candidates: k lists shaped like ``query``. Differentiable (train with BCE on it).
        """
        return torch.sigmoid(self.logits(query, candidates))

    def logits(self, query: list[LevelFeatures],
               candidates: list[list[LevelFeatures]]) -> torch.Tensor:
        """Pre-sigmoid fitness (k,); use with BCEWithLogits for numerically stable training."""
        if not candidates:
            return torch.zeros(0, device=query[0].xyz.device if query else 'cpu')
        if len(query) < self.num_levels or any(len(c) < self.num_levels for c in candidates):
            raise ModelError(f'MSGV needs {self.num_levels} levels per cloud')
        eigvecs, scores = [], []
        for s in range(self.num_levels):
            v_hat, sc = self.level_consistency(s, query[s], [c[s] for c in candidates])
            eigvecs.append(v_hat)
            scores.append(sc)
        parts = eigvecs + ([torch.stack(scores, 1)] if self.use_spectral_score else [])
        return self.head(torch.cat(parts, 1))

    def _capped(self, lv: LevelFeatures) -> tuple[torch.Tensor, torch.Tensor]:
        keep = coordinate_subset(lv.xyz, self.max_points_per_level)
        return lv.xyz[keep].float(), lv.feats[keep].float()

    def level_consistency(self, s: int, query: LevelFeatures, cands: list[LevelFeatures]
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """Sorted normalised eigenvector (k, lambda_s) and spectral score (k,) of level s."""
        lam = self.num_correspondences[s]
        mlp = self.feature_mlps[s]
        q_xyz, q_feat = self._capped(query)                                  # (Nq, 3), (Nq, C)
        fq = F.normalize(mlp(q_feat), dim=-1) if len(q_xyz) else None        # (Nq, D)
        # The candidates' capped points go through the MLP in one call (memoised at inference)
        # and are matched against the query (padded to the largest candidate, see _match_all).
        p_xyz, fp, counts = self._candidate_side(s, cands)                   # (M, 3), (M, D)
        corr_q, corr_p, conf, valid = self._match_all(q_xyz, fq, p_xyz, fp, counts, lam)
        # Chunks of candidates keep the (chunk, lam, lam) intermediates cache-sized: on CPU
        # that is several times faster than one (k, lam, lam) pass, with identical results.
        # candidate_chunk is sized for the first level's lam; coarser levels (smaller lam) take
        # proportionally more candidates per chunk (fewer op dispatches, same cache footprint).
        lam0 = self.num_correspondences[0]
        chunk = self.candidate_chunk * max(1, (lam0 * lam0) // max(1, lam * lam))
        out_v, out_sc = [], []
        for i in range(0, len(cands), chunk):
            part = slice(i, i + chunk)
            # M^T (bit for bit): the power iteration's products run as row-vector GEMMs.
            m = consistency_matrix(corr_q[part], corr_p[part], self.sigma_d_m[s], valid[part],
                                   conf[part] if self.soft_matching else None,
                                   transposed=True)                          # (c, lam, lam)
            v = leading_eigenvector(m, valid[part], self.power_iterations, transposed=True)
            out_v.append(sorted_minmax(v, valid[part]))
            out_sc.append(spectral_score(m, v, valid[part], transposed=True))
        return torch.cat(out_v), torch.cat(out_sc)

    def _candidate_side(self, s: int, cands: list[LevelFeatures]
                        ) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
        """Capped xyz (M, 3) and unit projected features (M, D) of the k candidates at level s,
        concatenated, with the per-candidate counts.

        Without autograd and in eval mode each candidate's part is memoised on its
        LevelFeatures object (weakly: the memo dies with the object) and on the level MLP's
        parameter versions; the misses go through the MLP in one call. Rows do not depend on
        the other rows of the batch (checked bit for bit on the shipped weights), so the result
        is the same as one pass over all candidates.
        """
        mlp = self.feature_mlps[s]
        cap = self.max_points_per_level
        if torch.is_grad_enabled() or self.training:
            p_xyz, p_feat, counts = capped_concat(cands, cap)
            fp = F.normalize(mlp(p_feat), dim=-1) if len(p_xyz) else p_feat
            return p_xyz, fp, counts
        key = (s, cap, tuple(p._version for p in mlp.parameters()))
        parts: list = [None] * len(cands)
        misses = []
        with _MEMO_LOCK:
            memo = self.__dict__.get('_candidate_memo')
            if memo is None:
                memo = self.__dict__['_candidate_memo'] = WeakIdKeyDictionary()
            for i, lv in enumerate(cands):
                hit = memo.get(lv)
                if hit is not None and hit[0] == key:
                    parts[i] = hit[1:]
                else:
                    misses.append(i)
        if misses:
            m_xyz, m_feat, m_counts = capped_concat([cands[i] for i in misses], cap)
            m_fp = F.normalize(mlp(m_feat), dim=-1)
            if len(misses) == len(cands):
                parts = None
            for i, x, f in zip(misses, m_xyz.split(m_counts), m_fp.split(m_counts)):
                x, f = x.clone(), f.clone()    # own storage: no batch pinned by one entry
                with _MEMO_LOCK:
                    memo[cands[i]] = (key, x, f)
                if parts is not None:
                    parts[i] = (x, f)
            if parts is None:
                return m_xyz, m_fp, m_counts
        counts = [int(x.shape[0]) for x, _ in parts]
        return torch.cat([x for x, _ in parts]), torch.cat([f for _, f in parts]), counts

    def clear_candidate_memo(self) -> None:
        """Forget the memoised candidate sides (benchmarks time the cold path with it)."""
        with _MEMO_LOCK:
            self.__dict__.pop('_candidate_memo', None)

    def __getstate__(self) -> dict:
        state = dict(super().__getstate__())
        state.pop('_candidate_memo', None)   # weak references do not pickle or deep-copy
        return state

    def _match_all(self, q_xyz: torch.Tensor, fq: torch.Tensor | None, p_xyz: torch.Tensor,
                   fp: torch.Tensor, counts: list[int], lam: int
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Top-lam correspondences of every candidate at once, padded to lam.

        q_xyz (Nq, 3) query-frame metres and fq (Nq, D) unit projected features; p_xyz (M, 3)
        and fp (M, D) the k candidates' capped points concatenated (``counts`` per candidate).
        The candidates are padded to P = max(counts); with autograd they are matched with one
        batched GEMM (k, Nq, P) and one max-with-indices pass, at inference by
        ``_best_matches`` (one candidate's (Nq, P) block at a time, in cache; same results).

        Returns corr_q (k, lam, 3), corr_p (k, lam, 3) candidate-frame metres of each query
        point's best match, conf (k, lam) feature confidence (1 + cos) / 2 in [0, 1] (ones when
        hard) and valid (k, lam) bool; the lam kept query points have the highest best-match
        similarity.
        """
        k, nq, dev = len(counts), int(q_xyz.shape[0]), q_xyz.device
        n = torch.tensor(counts, device=dev)                                 # (k,)
        n_corr = torch.where(n > 0, min(lam, nq), 0)
        valid = torch.arange(lam, device=dev)[None, :] < n_corr[:, None]     # (k, lam)
        if nq == 0 or max(counts, default=0) == 0:
            zeros = q_xyz.new_zeros((k, lam, 3))
            return zeros, zeros, q_xyz.new_zeros((k, lam)), valid
        width = max(counts)
        any_padded = min(counts) < width
        if any_padded:
            padded = torch.arange(width, device=dev)[None, :] >= n[:, None]  # (k, P)
            fp_pad = fp.new_zeros((k, width, fp.shape[1]))
            fp_pad[~padded] = fp                                             # (k, P, D)
            xyz_pad = p_xyz.new_zeros((k, width, 3))
            xyz_pad[~padded] = p_xyz                                         # (k, P, 3)
        else:  # every candidate has P points (the usual case at capped levels): no copy
            fp_pad, xyz_pad = fp.view(k, width, -1), p_xyz.view(k, width, 3)
        top = min(lam, nq)
        if torch.is_grad_enabled() and (fq.requires_grad or fp_pad.requires_grad):
            sim = torch.matmul(fq, fp_pad.transpose(1, 2))                   # (k, Nq, P)
            if any_padded:
                sim = sim.masked_fill(padded[:, None, :], -2.0)  # below any cosine: no match
            # One max-with-indices pass over all rows. An empty candidate's rows are all -2
            # and end up invalid.
            best_sim, best_all = sim.max(dim=2)                              # (k, Nq)
            sel = best_sim.topk(top, dim=1).indices                          # (k, top)
            best_j = torch.gather(best_all, 1, sel)                          # (k, top)
        else:
            best_sim, sel, best_j = _best_matches(fq, fp_pad, counts, top)
        corr_q = q_xyz[sel]                                                  # (k, top, 3)
        corr_p = torch.gather(xyz_pad, 1, best_j[:, :, None].expand(k, top, 3))
        # Soft matching: the match's similarity (1 + cos) / 2 in [0, 1] weights M; it carries
        # the gradient to the feature MLPs (positions stay hard, see the module docstring).
        conf = 0.5 * (torch.gather(best_sim, 1, sel) + 1.0) if self.soft_matching else \
            q_xyz.new_ones((k, top))
        pad = lam - top
        if pad:
            corr_q, corr_p = F.pad(corr_q, (0, 0, 0, pad)), F.pad(corr_p, (0, 0, 0, pad))
            conf = F.pad(conf, (0, pad))
        keep = valid.to(conf.dtype)
        return corr_q * keep[:, :, None], corr_p * keep[:, :, None], conf * keep, valid


# Width of the column blocks of ``_first_argmax``.
_ARGMAX_BLOCK = 64


def _first_argmax(rows: torch.Tensor) -> torch.Tensor:
    """Index (n,) of the first maximum of each row of rows (n, P), as ``rows.max(1)``.

    With P a multiple of _ARGMAX_BLOCK, by block maxima (a vectorised amax), the first block
    holding the row maximum and the first maximum inside it: the same index as one
    max-with-indices pass (first occurrence, NaN counted as the maximum like torch.max), for
    about a third of its cost on CPU.
    """
    n, width = rows.shape
    if width % _ARGMAX_BLOCK or width == _ARGMAX_BLOCK:
        return rows.argmax(1)
    blocks = rows.view(n, width // _ARGMAX_BLOCK, _ARGMAX_BLOCK)
    blk = blocks.amax(2).argmax(1)                                          # (n,)
    inner = blocks[torch.arange(n, device=rows.device), blk].argmax(1)     # (n,)
    return blk * _ARGMAX_BLOCK + inner


def _best_matches(fq: torch.Tensor, fp_pad: torch.Tensor, counts: list[int], top: int
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inference form of the best-match search of ``MSGV._match_all`` (no autograd).

    fq (Nq, D) unit query features, fp_pad (k, P, D) padded unit candidate features (rows past
    ``counts[c]`` unused). Returns best_sim (k, Nq) each query point's best cosine, sel (k, top)
    the ``top`` query points with the highest ones (as ``best_sim.topk(top, dim=1)``) and
    best_j (k, top) their best candidate points. One candidate at a time, so its (Nq, P)
    similarities stay in cache between the GEMM, the row maxima (amax) and the argmax of the
    selected rows only: the same values and indices as the batched GEMM + max-with-indices,
    ~30 % cheaper on CPU.
    """
    k, nq, width = len(counts), int(fq.shape[0]), int(fp_pad.shape[1])
    best_sim = fq.new_empty((k, nq))
    sel = torch.empty((k, top), dtype=torch.long, device=fq.device)
    best_j = torch.empty((k, top), dtype=torch.long, device=fq.device)
    buf = fq.new_empty((nq, width))
    fpt = fp_pad.transpose(1, 2)
    for c in range(k):
        torch.mm(fq, fpt[c], out=buf)
        if counts[c] < width:
            buf[:, counts[c]:] = -2.0        # below any cosine: never a match
        torch.amax(buf, 1, out=best_sim[c])
        sel[c] = best_sim[c:c + 1].topk(top, dim=1).indices[0]
        best_j[c] = _first_argmax(buf.index_select(0, sel[c]))
    return best_sim, sel, best_j
