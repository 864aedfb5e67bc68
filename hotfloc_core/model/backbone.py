"""HOTFormerLoc-lite: octree transformer with relay tokens, S levels fine -> coarse.

Layout (S = len(channels), default 3; octree depth D, stem_down s, level-0 depth L = D - s):
- stem: point moments of every depth-D octant (position, offset in the cell, covariance, log
  count) -> Linear -> s stride-2 octree convs -> level 0 (depth L, channels[0]).
- level 0 ("OctFormer" level): num_blocks[0] windowed transformer blocks (window patch_size,
  dilation alternating 1 / dilation), each preceded by a conditional positional encoding (CPE).
- pyramid: level 1 = Downsample(level 0) at depth L - 1; level j + 1 = Downsample(initial level j).
- relay tokens: one per window per pyramid level, max-pooled window features + ADaPE (MLP of the
  window's centroid mean and covariance), projected to a shared width.
- num_blocks[1] HOTFormer blocks: relay-token self-attention across all windows and levels of a
  cloud (RTSA), then per level a CPE + windowed attention over [relay token, window tokens]
  (H-OSA).
Windows never mix clouds, so a batch gives the same result as encoding its clouds one by one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from hotfloc_core.errors import ConfigError
from hotfloc_core.model.layers import (
    ConditionalPosEnc,
    OctreeDownsample,
    TransformerBlock,
    init_linear,
)
from hotfloc_core.octree import LevelLayout, Octree, OctreeLevel, build_octree, level_layout


@dataclass
class BackboneOutput:
    """feats[s]: (K_s, channels[s]) float32 for octree level ``levels[s]`` (fine -> coarse)."""

    feats: list[Tensor]
    levels: list[OctreeLevel]
    octree: Octree


STEM_FEATURES = 13  # position (3), offset in cell (3), point covariance (6), log count (1)


def octant_moments(octree: Octree) -> Tensor:
    """(K_D, 13) float32 point statistics of the finest octants, in cell units.

    Columns: normalised centroid (3, cube units), centroid offset from the cell centre (3,
    half-cells, in [-1, 1]), covariance of the octant's points (xx, xy, xz, yy, yz, zz,
    half-cells squared), log(point count). Sums only, so independent of point order.
    """
    finest = octree.levels[octree.max_depth]
    scaled = (octree.points_norm + 1) * (2 ** finest.depth / 2)  # cube -> cells, [0, 2^D)
    local = (scaled - scaled.floor()) * 2 - 1  # position inside the own cell, [-1, 1)
    iu = torch.triu_indices(3, 3, device=local.device)
    stacked = torch.cat([local, local[:, iu[0]] * local[:, iu[1]]], 1)  # (N, 9)
    sums = stacked.new_zeros(len(finest), 9).index_add_(0, finest.point_index, stacked)
    count = finest.count.to(torch.float32)[:, None]
    mean = sums / count
    offset = mean[:, :3]
    cov = mean[:, 3:] - offset[:, iu[0]] * offset[:, iu[1]]
    return torch.cat([finest.centroid_norm, offset, cov, torch.log(count)], 1)


class OctantStem(nn.Module):
    """Point moments of the depth-D octants -> Linear + LN + GELU -> ``stem_down`` stride-2
    octree convs (each LN + GELU) down to the level-0 depth."""

    def __init__(self, out_dim: int, stem_down: int) -> None:
        super().__init__()
        widths = [max(8, out_dim // 2 ** (stem_down - i)) for i in range(stem_down + 1)]
        widths[-1] = out_dim
        self.embed = nn.Sequential(nn.Linear(STEM_FEATURES, widths[0]), nn.LayerNorm(widths[0]),
                                   nn.GELU())
        self.downs = nn.ModuleList(OctreeDownsample(widths[i], widths[i + 1], bias=False, act=True)
                                   for i in range(stem_down))

    def forward(self, octree: Octree, target: Tensor, num_out: int) -> Tensor:
        """(num_out, C) features of the level-0 octants, at rows ``target // 8``.

        ``target`` (K,) int64 = output row * 8 + child slot for each octant one depth below
        level 0 (or output row * 8 for the level-0 octants themselves when stem_down = 0).
        """
        x = self.embed(octant_moments(octree))
        depth = octree.max_depth
        for i, down in enumerate(self.downs):
            lv = octree.levels[depth]
            last = i == len(self.downs) - 1
            tgt = target if last else lv.parent * 8 + lv.child_slot
            x = down(x, tgt, num_out if last else len(octree.levels[depth - 1]))
            depth -= 1
        if not self.downs:  # stem_down = 0: the finest octants are the level-0 octants
            x = x.new_zeros(num_out, x.shape[1]).index_copy(0, target // 8, x)
        return x


def window_stats(layout: LevelLayout, pos: Tensor) -> Tensor:
    """(W, 9) ADaPE input: mean (3) and unbiased covariance upper triangle (6) of the token
    positions ``pos`` (K, 3) per window (zeros where a window has fewer than 2 tokens)."""
    pw = layout.windows(layout.scatter(pos))  # (W, T, 3), zeros in padding
    valid = layout.window_valid().unsqueeze(-1).to(pos.dtype)
    n = valid.sum(1).clamp(min=1)  # (W, 1)
    mean = pw.sum(1) / n
    d = (pw - mean[:, None]) * valid
    cov = d.transpose(1, 2) @ d / (n - 1).clamp(min=1)[:, :, None]
    iu = torch.triu_indices(3, 3, device=pos.device)
    cov = cov[:, iu[0], iu[1]] * (n > 1).to(pos.dtype)
    return torch.cat([mean, cov], 1)


def dense_layout(batch: Tensor, batch_size: int) -> tuple[Tensor, Tensor, int]:
    """Rows of any order -> one padded row block per cloud.

    Returns slot (R,) int64 row in a (batch_size * size) layout, valid (batch_size, size) bool,
    and size (the largest count).
    """
    order = torch.argsort(batch, stable=True)
    counts = torch.bincount(batch, minlength=batch_size)
    size = int(counts.max())
    start = torch.cumsum(counts, 0) - counts
    sorted_batch = batch[order]
    rank = torch.arange(batch.shape[0], device=batch.device) - start[sorted_batch]
    slot = torch.empty_like(batch)
    slot[order] = sorted_batch * size + rank
    valid = torch.zeros(batch_size * size, dtype=torch.bool, device=batch.device)
    valid[slot] = True
    return slot, valid.view(batch_size, size), size


class HOTFormerBackbone(nn.Module):
    """Octree transformer backbone; ``forward(clouds) -> BackboneOutput``.

    clouds: list of (N_i, 3) float32 metres, body frame (already preprocessed).
    """

    def __init__(self, channels: list[int], num_heads: list[int], num_blocks: list[int],
                 octree_depth: int = 6, stem_down: int = 1, patch_size: int = 32,
                 dilation: int = 4, mlp_ratio: float = 2.0, drop_path: float = 0.1,
                 coordinates: str = 'cartesian', cpe_taps: int = 7) -> None:
        super().__init__()
        if len(channels) < 2 or len(num_heads) != len(channels) or len(num_blocks) != 2:
            raise ConfigError('backbone: need >= 2 channels entries, one head count per entry '
                              'and num_blocks = [level-0 blocks, HOTFormer blocks]')
        self.channels = list(channels)
        self.num_levels = len(channels)
        self.octree_depth = octree_depth
        self.level0_depth = octree_depth - stem_down
        if self.level0_depth - (self.num_levels - 1) < 1:
            raise ConfigError(f'backbone: octree_depth {octree_depth} - stem_down {stem_down} '
                              f'leaves no room for {self.num_levels} levels')
        self.patch_size = patch_size
        self.dilation = dilation
        self.coordinates = coordinates
        self.cpe_taps = cpe_taps
        n0, n1 = num_blocks
        rates = torch.linspace(0, drop_path, n0 + n1).tolist()
        self.stem = OctantStem(channels[0], stem_down)
        self.level0_cpe = nn.ModuleList(ConditionalPosEnc(channels[0], cpe_taps)
                                        for _ in range(n0))
        self.level0_blocks = nn.ModuleList(
            TransformerBlock(channels[0], num_heads[0], mlp_ratio, rates[i]) for i in range(n0))
        self.downs = nn.ModuleList(OctreeDownsample(channels[j], channels[j + 1])
                                   for j in range(self.num_levels - 1))
        pyr = channels[1:]
        pyr_heads = num_heads[1:]
        self.rt_dim = max(pyr)
        rt_heads = pyr_heads[pyr.index(self.rt_dim)]
        self.adape = nn.Sequential(nn.Linear(9, self.rt_dim), nn.GELU(),
                                   nn.Linear(self.rt_dim, self.rt_dim))
        self.adape_proj = nn.ModuleList(nn.Linear(self.rt_dim, c) for c in pyr)
        self.rt_up_init = nn.ModuleList(self._proj(c, self.rt_dim) for c in pyr)
        self.rtsa = nn.ModuleList(
            TransformerBlock(self.rt_dim, rt_heads, mlp_ratio, rates[n0 + i]) for i in range(n1))
        self.rt_down = nn.ModuleList(
            nn.ModuleList(self._proj(self.rt_dim, c) for c in pyr) for _ in range(n1))
        self.rt_up = nn.ModuleList(
            nn.ModuleList(self._proj(c, self.rt_dim) for c in pyr) for _ in range(n1 - 1))
        self.hosa_cpe = nn.ModuleList(
            nn.ModuleList(ConditionalPosEnc(c, cpe_taps) for c in pyr) for _ in range(n1))
        self.hosa = nn.ModuleList(
            nn.ModuleList(TransformerBlock(c, h, mlp_ratio, rates[n0 + i])
                          for c, h in zip(pyr, pyr_heads)) for i in range(n1))
        self.out_norms = nn.ModuleList(nn.LayerNorm(c) for c in channels)
        init_linear(self)

    @staticmethod
    def _proj(a: int, b: int) -> nn.Module:
        return nn.Identity() if a == b else nn.Linear(a, b)

    @classmethod
    def from_config(cls, cfg) -> HOTFormerBackbone:
        """From a ``BackboneConfig``."""
        return cls(list(cfg.channels), list(cfg.num_heads), list(cfg.num_blocks),
                   cfg.octree_depth, cfg.stem_down, cfg.patch_size, cfg.dilation, cfg.mlp_ratio,
                   cfg.drop_path, cfg.coordinates, cfg.cpe_taps)

    @property
    def level_depths(self) -> list[int]:
        return [self.level0_depth - s for s in range(self.num_levels)]

    def build_octree(self, clouds: list[Tensor]) -> Octree:
        return build_octree(clouds, self.octree_depth, self.level_depths[-1], self.coordinates)

    def forward(self, clouds: list[Tensor]) -> BackboneOutput:
        octree = self.build_octree(clouds)
        B = octree.batch_size
        levels = [octree.levels[d] for d in self.level_depths]
        layouts = [level_layout(levels[0].batch, B, self.patch_size, self.dilation)]
        layouts += [level_layout(lv.batch, B, self.patch_size, 1) for lv in levels[1:]]
        # Stem straight into the padded level-0 rows.
        finer = octree.levels.get(levels[0].depth + 1)
        if finer is not None:
            target = layouts[0].slot[finer.parent] * 8 + finer.child_slot
        else:
            target = layouts[0].slot * 8
        x = self.stem(octree, target, layouts[0].num_rows)
        x = self._level0(x, octree, levels[0], layouts[0])
        xs = [x]
        # Pyramid levels from the initial features of the next finer level.
        cur = x
        for j, down in enumerate(self.downs):
            fine, lay_f, lay_c = levels[j], layouts[j], layouts[j + 1]
            target = lay_c.slot[fine.parent] * 8 + fine.child_slot
            cur = down(lay_f.gather(cur), target, lay_c.num_rows)
            xs.append(cur)
        xs[1:] = self._hotformer(xs[1:], octree, levels[1:], layouts[1:], B)
        feats = [norm(lay.gather(f)) for norm, lay, f in zip(self.out_norms, layouts, xs)]
        return BackboneOutput(feats, levels, octree)

    def _neighbours(self, octree: Octree, level: OctreeLevel, layout: LevelLayout) -> Tensor:
        return layout.padded_neighbours(octree.neighbours(level.depth, self.cpe_taps))

    def _level0(self, x: Tensor, octree: Octree, level: OctreeLevel, layout: LevelLayout
                ) -> Tensor:
        if not self.level0_blocks:
            return x
        B = octree.batch_size
        nbr = self._neighbours(octree, level, layout)
        valid = layout.valid[:, None].to(x.dtype)
        masks = [layout.attention_mask(dilated=False), layout.attention_mask(dilated=True)]
        for i, (cpe, block) in enumerate(zip(self.level0_cpe, self.level0_blocks)):
            dilated = i % 2 == 1
            x = cpe(x, nbr, valid)
            xw = block(layout.windows(x, dilated), masks[dilated], layout.window_batch, B + 1)
            x = layout.unwindows(xw, dilated)
        return x

    def _hotformer(self, xs: list[Tensor], octree: Octree, levels: list[OctreeLevel],
                   layouts: list[LevelLayout], B: int) -> list[Tensor]:
        masks = [lay.attention_mask(extra_tokens=1) for lay in layouts]
        nbrs = [self._neighbours(octree, lv, lay) for lv, lay in zip(levels, layouts)]
        valids = [lay.valid[:, None].to(x.dtype) for lay, x in zip(layouts, xs)]
        # Relay-token initialisation: masked max-pool per window + ADaPE.
        rts = []
        for j, (x, lay, lv) in enumerate(zip(xs, layouts, levels)):
            xw = lay.windows(x).masked_fill(~lay.window_valid()[..., None], float('-inf'))
            pooled = xw.amax(1)
            pooled = torch.where(torch.isfinite(pooled), pooled, torch.zeros_like(pooled))
            ada = self.adape_proj[j](self.adape(window_stats(lay, lv.centroid_norm)))
            rts.append(self.rt_up_init[j](pooled + ada))
        sizes = [r.shape[0] for r in rts]
        # RTSA sequences: one per cloud, plus one (id B) for the relay tokens of sink blocks.
        rt_batch = torch.cat([lay.window_batch for lay in layouts])
        rt_slot, rt_valid, rt_size = dense_layout(rt_batch, B + 1)
        rt_mask = rt_valid.clone()
        rt_mask[:, 0] |= ~rt_mask.any(1)
        rt_mask = rt_mask[:, None, None, :]
        rt_ids = torch.arange(B + 1, device=rt_batch.device)
        rt = torch.cat(rts, 0)
        for i, rtsa in enumerate(self.rtsa):
            dense = rt.new_zeros((B + 1) * rt_size, rt.shape[1]).index_copy(0, rt_slot, rt)
            dense = rtsa(dense.view(B + 1, rt_size, -1), rt_mask, rt_ids, B + 1)
            rt = dense.view((B + 1) * rt_size, -1).index_select(0, rt_slot)
            new_rts, new_xs = [], []
            for j, rt_j in enumerate(torch.split(rt, sizes)):
                lay = layouts[j]
                x = self.hosa_cpe[i][j](xs[j], nbrs[j], valids[j])
                tokens = torch.cat([self.rt_down[i][j](rt_j)[:, None], lay.windows(x)], 1)
                tokens = self.hosa[i][j](tokens, masks[j], lay.window_batch, B + 1)
                new_xs.append(lay.unwindows(tokens[:, 1:]))
                if i + 1 < len(self.rtsa):  # the last block's relay tokens are not used
                    new_rts.append(self.rt_up[i][j](tokens[:, 0]))
            xs = new_xs
            if new_rts:
                rt = torch.cat(new_rts, 0)
        return xs
