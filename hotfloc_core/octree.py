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
DENSE_LOOKUP_MAX_CELLS = 1 << 22  # neighbour search uses a dense key table up to this size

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
    clouds = [c.to(device=device, dtype=torch.float32) for c in clouds]
    if coordinates not in ('cartesian', 'cylindrical'):
        raise InputError(f"unknown coordinates '{coordinates}' (cartesian|cylindrical)")
    norms, shifts, scales = [], [], []
    for i, c in enumerate(clouds):  # per cloud: B is small, the work is vectorised over points
        if not bool(torch.isfinite(c).all()):
            raise InputError(f'cloud {i}: NaN or infinite coordinates')
        lo, hi = c.amin(0), c.amax(0)
        shift = (lo + hi) / 2
        centred = c - shift
        if coordinates == 'cartesian':
            scale = ((hi - lo).amax() / (2 * CUBE_MARGIN)).clamp(min=1e-3)
            norm = centred / scale
        else:
            # Scale so that the xy radius and |z| both fit inside the unit cylinder.
            radius = centred[:, :2].norm(dim=1)
            scale = (torch.maximum(radius.amax(), centred[:, 2].abs().amax())
                     / CUBE_MARGIN).clamp(min=1e-3)
            rho = (radius / scale * 2 - 1).clamp(-CUBE_MARGIN, CUBE_MARGIN)
            phi = torch.atan2(centred[:, 1], centred[:, 0]) / math.pi * CUBE_MARGIN
            norm = torch.stack([rho, phi, centred[:, 2] / scale], 1)
        norms.append(norm)
        shifts.append(shift)
        scales.append(scale)
    sizes = torch.tensor([c.shape[0] for c in clouds], device=device)
    point_batch = torch.repeat_interleave(torch.arange(len(clouds), device=device), sizes)
    points_m = clouds[0] if len(clouds) == 1 else torch.cat(clouds, 0)
    points_norm = norms[0] if len(norms) == 1 else torch.cat(norms, 0)
    return points_m, points_norm, point_batch, torch.stack(shifts), torch.stack(scales)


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
    # One scatter for all sums: metric xyz (3), normalised xyz (3), count (1).
    stacked = torch.cat([points_m, points_norm, torch.ones_like(points_m[:, :1])], 1)
    sums = stacked.new_zeros(keys.shape[0], 7).index_add_(0, point_index, stacked)

    levels: dict[int, OctreeLevel] = {}
    depth = max_depth
    while True:
        batch = keys // (8 ** depth)
        mean = sums[:, :6] / sums[:, 6:]
        level = OctreeLevel(depth, keys, batch, mean[:, 3:], mean[:, :3],
                            sums[:, 6].round().long(), torch.full_like(keys, -1), point_index)
        levels[depth] = level
        if depth == min_depth:
            break
        # keys are sorted, so their parents' keys are too: a run-length unique suffices
        parent_keys, parent = torch.unique_consecutive(keys >> 3, return_inverse=True)
        level.parent = parent
        sums = sums.new_zeros(parent_keys.shape[0], 7).index_add_(0, parent, sums)
        point_index = parent[point_index]
        keys = parent_keys
        depth -= 1
    return Octree(levels, points_norm, point_batch, shift, scale, len(clouds), coordinates)


def _axis_mask(axis: int, depth: int) -> int:
    """Bits of one axis (0 = x, 1 = y, 2 = z) in a depth-``depth`` Morton key."""
    return sum(1 << (3 * b + 2 - axis) for b in range(depth))


def neighbour_table(level: OctreeLevel, taps: int = 27) -> Tensor:
    """(K, taps) int64 index of each stencil neighbour (OFFSETS_27 / _7 order); K if empty.

    Neighbour keys come from dilated-integer arithmetic on the Morton bits (+-1 per axis),
    then a binary search in the sorted keys of the level.
    """
    offsets = {27: OFFSETS_27, 7: OFFSETS_7}[taps].tolist()
    d = level.depth
    K = len(level)
    cube = 8 ** d
    morton = level.keys % cube
    base = level.keys - morton  # batch * 8**d
    cells = morton_decode(morton)
    res = 2 ** d
    variants, inside = [], []  # per axis: bits for offset -1, 0, +1 and their validity
    for axis in range(3):
        mask = _axis_mask(axis, d)
        unit = 1 << (2 - axis)
        bits = morton & mask
        minus = (bits - unit) & mask
        plus = ((bits | ~mask) + unit) & mask
        variants.append((minus, bits, plus))
        c = cells[:, axis]
        inside.append((c > 0, None, c < res - 1))
    nb_keys, nb_inside = [], []
    for dx, dy, dz in offsets:
        key = variants[0][dx + 1] | variants[1][dy + 1] | variants[2][dz + 1]
        ok = None
        for axis, o in enumerate((dx, dy, dz)):
            if o:
                flag = inside[axis][o + 1]
                ok = flag if ok is None else ok & flag
        nb_keys.append(base + key)
        nb_inside.append(ok if ok is not None else torch.ones_like(morton, dtype=torch.bool))
    nb_keys = torch.stack(nb_keys, 1)  # (K, taps)
    nb_inside = torch.stack(nb_inside, 1)
    num_cells = (int(level.batch[-1]) + 1) * cube if K else 0
    if num_cells <= DENSE_LOOKUP_MAX_CELLS:
        # Dense key -> index table: one direct lookup per neighbour.
        table = torch.full((num_cells + 1,), K, dtype=torch.long, device=level.keys.device)
        table[level.keys] = torch.arange(K, device=level.keys.device)
        idx = table[torch.where(nb_inside, nb_keys, torch.full_like(nb_keys, num_cells))]
        return idx
    pos = torch.searchsorted(level.keys, nb_keys).clamp_(max=K - 1)
    found = nb_inside & (level.keys[pos] == nb_keys)
    return torch.where(found, pos, torch.full_like(pos, K))


@dataclass
class LevelLayout:
    """Padded window layout of one octree level; each window holds tokens of one cloud only.

    The backbone keeps a level's features as (P, C) rows, P = num_windows * size: every cloud's
    tokens (Morton order) followed by padding up to a multiple of ``size * dilation`` (the
    dilation block). Window w = rows [w * size, (w + 1) * size), so undilated windows are a free
    ``view``; a dilated window takes every ``dilation``-th row of a block. The last row is
    always padding (a "sink" row that stands for empty neighbours); when the last cloud needs
    no padding, an extra all-padding block with cloud id B is appended for it.

    slot: (K,) int64 padded row of each real token (level order).
    valid: (P,) bool, True on real-token rows. window_batch: (W,) int64 cloud of each window
    (B for the windows of an appended sink block).
    """

    slot: Tensor
    valid: Tensor
    window_batch: Tensor
    size: int
    dilation: int

    @property
    def num_rows(self) -> int:
        return int(self.valid.shape[0])

    @property
    def num_windows(self) -> int:
        return self.num_rows // self.size

    @property
    def sink(self) -> int:
        return self.num_rows - 1

    def scatter(self, x: Tensor) -> Tensor:
        """(K, C) level-order rows -> (P, C) padded rows (zeros in padding)."""
        out = x.new_zeros(self.num_rows, x.shape[1])
        out.index_copy_(0, self.slot, x)
        return out

    def gather(self, x: Tensor) -> Tensor:
        """(P, C) padded rows -> (K, C) real rows in level order."""
        return x.index_select(0, self.slot)

    def windows(self, x: Tensor, dilated: bool = False) -> Tensor:
        """(P, C) -> (W, size, C); ``dilated`` uses the dilated partition (a copy)."""
        C = x.shape[-1]
        if not dilated or self.dilation == 1:
            return x.view(self.num_windows, self.size, C)
        d = self.dilation
        return x.view(-1, self.size, d, C).transpose(1, 2).reshape(-1, self.size, C)

    def unwindows(self, xw: Tensor, dilated: bool = False) -> Tensor:
        """Inverse of ``windows``: (W, size, C) -> (P, C)."""
        C = xw.shape[-1]
        if not dilated or self.dilation == 1:
            return xw.reshape(self.num_rows, C)
        d = self.dilation
        return xw.view(-1, d, self.size, C).transpose(1, 2).reshape(self.num_rows, C)

    def window_valid(self, dilated: bool = False) -> Tensor:
        """(W, size) bool validity of each window slot."""
        return self.windows(self.valid[:, None], dilated)[..., 0]

    def attention_mask(self, dilated: bool = False, extra_tokens: int = 0) -> Tensor:
        """(W, 1, 1, extra + size) bool SDPA key mask; no window is fully masked.

        ``extra_tokens`` always-valid tokens (relay tokens) are assumed prepended.
        """
        valid = self.window_valid(dilated).clone()
        if extra_tokens == 0:
            valid[:, 0] |= ~valid.any(1)  # empty windows attend to one padding token
        else:
            valid = torch.cat([valid.new_ones(valid.shape[0], extra_tokens), valid], 1)
        return valid[:, None, None, :]

    def padded_neighbours(self, neighbours: Tensor) -> Tensor:
        """(taps, P) int64 padded-row neighbour table from a (K, taps) token table (K = empty).

        Empty neighbours and padding rows point at the sink row.
        """
        K, taps = neighbours.shape
        slot_ext = torch.cat([self.slot, self.slot.new_full((1,), self.sink)])
        table = self.slot.new_full((self.num_rows, taps), self.sink)
        table[self.slot] = slot_ext[neighbours]
        return table.t().contiguous()


def level_layout(batch: Tensor, batch_size: int, size: int, dilation: int = 1) -> LevelLayout:
    """Layout of tokens sorted batch-major (``batch`` (K,) int64 non-decreasing), see LevelLayout.

    Every cloud is padded to a multiple of ``size * dilation``; if that leaves the last row a
    real token, one extra all-padding block is appended for the sink row.
    """
    block = size * dilation
    counts = torch.bincount(batch, minlength=batch_size)
    padded = (counts + block - 1) // block * block
    if int(padded[-1]) == int(counts[-1]):  # last row not padding: add a sink block (id B)
        padded = torch.cat([padded, padded.new_full((1,), block)])
    start = torch.cumsum(counts, 0) - counts
    pstart = torch.cumsum(padded, 0) - padded
    slot = pstart[batch] + torch.arange(batch.shape[0], device=batch.device) - start[batch]
    valid = torch.zeros(int(padded.sum()), dtype=torch.bool, device=batch.device)
    valid[slot] = True
    window_batch = torch.repeat_interleave(
        torch.arange(len(padded), device=batch.device), padded // size)
    return LevelLayout(slot, valid, window_batch, size, dilation)
