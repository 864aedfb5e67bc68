"""Point clouds -> batched octrees in plain PyTorch (no ocnn), plus octree attention windows.

Conventions
- Each cloud is normalised independently into the octree cube [-1, 1]^3: centre = bounding-box
  centre, scale = max extent / (2 * 0.999) (cartesian). The cylindrical variant maps the
  normalised (x, y, z) to (2 rho - 1, phi / pi, z) before building the octree.
- At depth d the cube has 2^d cells per axis. An octant's key is ``batch * 8**d + morton``, where
  ``morton`` interleaves the cell bits as x*4 + y*2 + z per level (x most significant). Octants
  of every depth are stored sorted by key, i.e. batch-major and Morton (z-order) within a cloud.
- ``parent`` of an octant at depth d is its index in depth d - 1 (key >> 3).
- Only non-empty octants exist. Each carries the mean of the input points inside it
  (``centroid_m``: metres, body frame; ``centroid_norm``: octree-cube units).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from hotfloc_core.errors import InputError

CUBE_MARGIN = 0.999  # normalised points lie in [-0.999, 0.999]

# Neighbour offsets of the 3x3x3 stencil, slot = 9 (dx + 1) + 3 (dy + 1) + (dz + 1).
OFFSETS_27 = torch.tensor([[dx, dy, dz] for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                           for dz in (-1, 0, 1)], dtype=torch.long)
# Centre + 6 face neighbours.
OFFSETS_7 = torch.tensor([[0, 0, 0], [-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1],
                          [0, 0, 1]], dtype=torch.long)


def _spread_bits(v: Tensor) -> Tensor:
    """Insert two zero bits between each of the low 10 bits of int64 ``v``."""
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    v = (v | (v << 2)) & 0x09249249
    return v


def _compact_bits(v: Tensor) -> Tensor:
    """Inverse of ``_spread_bits``."""
    v = v & 0x09249249
    v = (v | (v >> 2)) & 0x030C30C3
    v = (v | (v >> 4)) & 0x0300F00F
    v = (v | (v >> 8)) & 0x030000FF
    v = (v | (v >> 16)) & 0x3FF
    return v


def morton_encode(ijk: Tensor) -> Tensor:
    """(N, 3) int64 cells (each < 1024) -> (N,) int64 Morton keys, x most significant."""
    ijk = ijk.long()
    x, y, z = _spread_bits(ijk[:, 0]), _spread_bits(ijk[:, 1]), _spread_bits(ijk[:, 2])
    return (x << 2) | (y << 1) | z


def morton_decode(key: Tensor) -> Tensor:
    """(N,) int64 Morton keys -> (N, 3) int64 cell coordinates."""
    return torch.stack([_compact_bits(key >> 2), _compact_bits(key >> 1), _compact_bits(key)], 1)


@dataclass
class OctreeLevel:
    """Non-empty octants of one depth for the whole batch, sorted by key.

    keys: (K,) int64 ``batch * 8**depth + morton``. batch: (K,) int64.
    centroid_norm: (K, 3) float32 mean of the normalised points (octree cube units, [-1, 1]).
    centroid_m: (K, 3) float32 mean of the input points, metres, body frame.
    count: (K,) int64 points per octant.
    parent: (K,) int64 index into depth - 1 (-1 where that depth was not built).
    point_index: (N,) int64 octant of every input point.
    """

    depth: int
    keys: Tensor
    batch: Tensor
    centroid_norm: Tensor
    centroid_m: Tensor
    count: Tensor
    parent: Tensor
    point_index: Tensor

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    @property
    def child_slot(self) -> Tensor:
        """(K,) int64 position 0..7 of each octant inside its parent (4x + 2y + z)."""
        return self.keys & 7

    @property
    def cells(self) -> Tensor:
        """(K, 3) int64 integer cell coordinates at this depth."""
        return morton_decode(self.keys % (8 ** self.depth))


@dataclass
class Octree:
    """A batch of B clouds as an octree with depths ``min_depth .. max_depth``.

    points_norm: (N, 3) float32 normalised points (octree cube). point_batch: (N,) int64.
    shift: (B, 3) float32 metres (bbox centres). scale: (B,) float32 metres per cube unit.
    """

    levels: dict[int, OctreeLevel]
    points_norm: Tensor
    point_batch: Tensor
    shift: Tensor
    scale: Tensor
    batch_size: int
    coordinates: str = 'cartesian'
    _neighbour_cache: dict = field(default_factory=dict, repr=False)

    @property
    def max_depth(self) -> int:
        return max(self.levels)

    @property
    def min_depth(self) -> int:
        return min(self.levels)

    def neighbours(self, depth: int, taps: int = 27) -> Tensor:
        """(K, taps) int64 neighbour octant index per stencil slot; K (a zero row) where empty."""
        cache_key = (depth, taps)
        if cache_key not in self._neighbour_cache:
            self._neighbour_cache[cache_key] = neighbour_table(self.levels[depth], taps)
        return self._neighbour_cache[cache_key]


def normalise_clouds(clouds: list[Tensor], coordinates: str = 'cartesian'
                     ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Concatenate and normalise clouds into the octree cube.

    Returns points_m (N, 3) float32 metres, points_norm (N, 3) float32 in [-1, 1],
    point_batch (N,) int64, shift (B, 3) float32 metres, scale (B,) float32 metres/unit.
    """
    if not clouds:
        raise InputError('encode needs at least one cloud')
    for i, c in enumerate(clouds):
        if c.ndim != 2 or c.shape[1] != 3:
            raise InputError(f'cloud {i}: expected (N, 3) points, got {tuple(c.shape)}')
        if c.shape[0] == 0:
            raise InputError(f'cloud {i}: no points')
    device = clouds[0].device
    points_m = torch.cat([c.to(device=device, dtype=torch.float32) for c in clouds], 0)
    if not bool(torch.isfinite(points_m).all()):
        raise InputError('clouds contain NaN or infinite coordinates')
    sizes = torch.tensor([c.shape[0] for c in clouds], device=device)
    point_batch = torch.repeat_interleave(torch.arange(len(clouds), device=device), sizes)
    B = len(clouds)
    idx3 = point_batch[:, None].expand(-1, 3)
    lo = torch.full((B, 3), math.inf, device=device).scatter_reduce(
        0, idx3, points_m, 'amin', include_self=True)
    hi = torch.full((B, 3), -math.inf, device=device).scatter_reduce(
        0, idx3, points_m, 'amax', include_self=True)
    shift = (lo + hi) / 2
    centred = points_m - shift[point_batch]
    if coordinates == 'cartesian':
        scale = ((hi - lo).amax(1) / (2 * CUBE_MARGIN)).clamp(min=1e-3)
        points_norm = centred / scale[point_batch, None]
    elif coordinates == 'cylindrical':
        # Scale so that the xy radius and |z| both fit inside the unit cylinder.
        radial = torch.cat([centred[:, :2].norm(dim=1, keepdim=True), centred[:, 2:].abs()], 1)
        extent = torch.zeros(B, device=device).scatter_reduce(
            0, point_batch, radial.amax(1), 'amax', include_self=True)
        scale = (extent / CUBE_MARGIN).clamp(min=1e-3)
        p = centred / scale[point_batch, None]
        rho = p[:, :2].norm(dim=1) * 2 - 1
        phi = torch.atan2(p[:, 1], p[:, 0]) / math.pi * CUBE_MARGIN
        points_norm = torch.stack([rho.clamp(-CUBE_MARGIN, CUBE_MARGIN), phi, p[:, 2]], 1)
    else:
        raise InputError(f"unknown coordinates '{coordinates}' (cartesian|cylindrical)")
    return points_m, points_norm, point_batch, shift, scale


def build_octree(clouds: list[Tensor], max_depth: int, min_depth: int = 1,
                 coordinates: str = 'cartesian') -> Octree:
    """Build the octree of a batch of clouds ((N_i, 3) float32 metres, body frame).

    Depths ``min_depth..max_depth`` are built (max_depth <= 10). Octant order at every depth is
    the key order (batch-major, Morton within a cloud), so the result does not depend on the
    order of the input points (centroids up to float rounding).
    """
    if not 1 <= min_depth <= max_depth <= 10:
        raise InputError(f'octree depths must satisfy 1 <= {min_depth} <= {max_depth} <= 10')
    points_m, points_norm, point_batch, shift, scale = normalise_clouds(clouds, coordinates)
    res = 2 ** max_depth
    cells = ((points_norm + 1) * (res / 2)).floor().long().clamp_(0, res - 1)
    point_keys = point_batch * (8 ** max_depth) + morton_encode(cells)

    keys, point_index = torch.unique(point_keys, sorted=True, return_inverse=True)
    K = keys.shape[0]
    ones = torch.ones(points_m.shape[0], dtype=torch.long, device=points_m.device)
    count = torch.zeros(K, dtype=torch.long, device=keys.device).index_add_(0, point_index, ones)
    sum_m = torch.zeros(K, 3, device=keys.device).index_add_(0, point_index, points_m)
    sum_n = torch.zeros(K, 3, device=keys.device).index_add_(0, point_index, points_norm)

    levels: dict[int, OctreeLevel] = {}
    depth = max_depth
    while True:
        batch = keys // (8 ** depth)
        cnt = count.unsqueeze(1).float()
        level = OctreeLevel(depth, keys, batch, sum_n / cnt, sum_m / cnt, count,
                            torch.full_like(keys, -1), point_index)
        levels[depth] = level
        if depth == min_depth:
            break
        parent_keys, parent = torch.unique(keys >> 3, sorted=True, return_inverse=True)
        level.parent = parent
        Kp = parent_keys.shape[0]
        count = torch.zeros(Kp, dtype=torch.long, device=keys.device).index_add_(0, parent, count)
        sum_m = torch.zeros(Kp, 3, device=keys.device).index_add_(0, parent, sum_m)
        sum_n = torch.zeros(Kp, 3, device=keys.device).index_add_(0, parent, sum_n)
        point_index = parent[point_index]
        keys = parent_keys
        depth -= 1
    return Octree(levels, points_norm, point_batch, shift, scale, len(clouds), coordinates)


def neighbour_table(level: OctreeLevel, taps: int = 27) -> Tensor:
    """(K, taps) int64 index of each stencil neighbour (OFFSETS_27 / _7 order); K if empty."""
    offsets = {27: OFFSETS_27, 7: OFFSETS_7}[taps].to(level.keys.device)
    res = 2 ** level.depth
    cells = level.cells
    nb = cells[:, None, :] + offsets[None]  # (K, taps, 3)
    inside = ((nb >= 0) & (nb < res)).all(-1)
    nb_keys = level.batch[:, None] * (8 ** level.depth) + morton_encode(
        nb.clamp(0, res - 1).reshape(-1, 3)).view(nb.shape[:2])
    pos = torch.searchsorted(level.keys, nb_keys).clamp_(max=len(level) - 1)
    found = inside & (level.keys[pos] == nb_keys)
    return torch.where(found, pos, torch.full_like(pos, len(level)))


@dataclass
class WindowPartition:
    """Fixed-size attention windows over one octree level; each window holds one cloud only.

    Every cloud's token list (Morton order) is padded at its tail to a multiple of
    ``size * dilation``; a dilated window takes every ``dilation``-th token of a block of
    ``size * dilation`` consecutive tokens.

    slot: (K,) int64 flat position ``window * size + j`` of each token.
    valid: (W, size) bool, True where a slot holds a real token.
    window_batch: (W,) int64 cloud of each window.
    """

    slot: Tensor
    valid: Tensor
    window_batch: Tensor
    size: int
    dilation: int

    @property
    def num_windows(self) -> int:
        return int(self.valid.shape[0])

    def to_windows(self, x: Tensor) -> Tensor:
        """(K, C) tokens -> (W, size, C) with zeros in padded slots."""
        out = x.new_zeros(self.num_windows * self.size, x.shape[1])
        return out.index_copy(0, self.slot, x).view(self.num_windows, self.size, x.shape[1])

    def from_windows(self, xw: Tensor) -> Tensor:
        """(W, size, C) -> (K, C) real tokens in level order."""
        return xw.reshape(-1, xw.shape[-1]).index_select(0, self.slot)

    def attention_mask(self, extra_tokens: int = 0) -> Tensor:
        """(W, 1, 1, extra + size) bool key mask for SDPA; never all-False in a window.

        ``extra_tokens`` always-valid tokens (relay tokens) are assumed prepended.
        """
        valid = self.valid.clone()
        if extra_tokens == 0:
            valid[:, 0] |= ~valid.any(1)  # empty windows attend to one zero padding token
        else:
            valid = torch.cat([valid.new_ones(valid.shape[0], extra_tokens), valid], 1)
        return valid[:, None, None, :]


def window_partition(batch: Tensor, batch_size: int, size: int, dilation: int = 1
                     ) -> WindowPartition:
    """Window partition of tokens sorted batch-major (``batch`` (K,) int64, non-decreasing)."""
    block = size * dilation
    counts = torch.bincount(batch, minlength=batch_size)
    padded = (counts + block - 1) // block * block
    start = torch.cumsum(counts, 0) - counts
    pstart = torch.cumsum(padded, 0) - padded
    rank = torch.arange(batch.shape[0], device=batch.device) - start[batch]
    pos = pstart[batch] + rank  # position in the padded sequence
    blk, within = pos // block, pos % block
    window = blk * dilation + within % dilation
    slot = window * size + within // dilation
    total_windows = int(padded.sum()) // size
    valid = torch.zeros(total_windows * size, dtype=torch.bool, device=batch.device)
    valid[slot] = True
    window_batch = torch.repeat_interleave(
        torch.arange(batch_size, device=batch.device), padded // size)
    return WindowPartition(slot, valid.view(total_windows, size), window_batch, size, dilation)
