"""Vectorised triangle-mesh primitives in the map frame (metres), collected then merged once.

``Primitives`` accumulates tapered cylinders (trunks, branches, poles, logs), foliage cards
(small random triangles), boxes (buildings, cars) and raw meshes (rocks, decimated m_tree
instances); ``to_mesh()`` returns vertices (V, 3) float32 and triangles (F, 3) uint32.
"""

from __future__ import annotations

import numpy as np


def _orthonormal(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (M, 3) orthogonal to each unit axis (M, 3) and to each other."""
    helper = np.where(np.abs(axis[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(axis, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(axis, u)


def cylinders(p0: np.ndarray, p1: np.ndarray, r0: np.ndarray, r1: np.ndarray,
              sides: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Open tapered cylinders from p0 (M, 3) to p1 (M, 3) with end radii r0, r1 (M,)."""
    m = len(p0)
    if m == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    axis = p1 - p0
    length = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = axis / np.maximum(length, 1e-9)
    u, v = _orthonormal(axis)
    ang = np.linspace(0.0, 2 * np.pi, sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * v[:, None]
    bottom = p0[:, None] + r0[:, None, None] * ring
    top = p1[:, None] + r1[:, None, None] * ring
    verts = np.concatenate([bottom, top], axis=1).reshape(-1, 3)
    i = np.arange(sides)
    j = (i + 1) % sides
    quad = np.stack([np.stack([i, j, sides + i], 1), np.stack([j, sides + j, sides + i], 1)], 1)
    tri = quad.reshape(-1, 3)
    faces = (tri[None] + (2 * sides * np.arange(m))[:, None, None]).reshape(-1, 3)
    return verts, faces


def cards(centres: np.ndarray, sizes: np.ndarray, normals: np.ndarray, phases: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Foliage: one triangle of circumradius ``sizes`` (M,) per centre, plane normal (M, 3)
    (any length), in-plane rotation ``phases`` (M,) radians."""
    m = len(centres)
    if m == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    normal = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
    u, v = _orthonormal(normal)
    ang = phases[:, None] + np.array([0.0, 2.0944, 4.1888])[None]
    verts = centres[:, None] + sizes[:, None, None] * (
        np.cos(ang)[..., None] * u[:, None] + np.sin(ang)[..., None] * v[:, None])
    faces = np.arange(3 * m).reshape(m, 3)
    return verts.reshape(-1, 3), faces


_BOX_V = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                   [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float64) / 2
_BOX_F = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                   [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])


def boxes(centres: np.ndarray, sizes: np.ndarray, yaws: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Closed boxes: centres (M, 3), full sizes (M, 3), yaw (M,) radians about z."""
    m = len(centres)
    if m == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    local = _BOX_V[None] * sizes[:, None]
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    verts = np.stack([x, y, local[..., 2]], -1) + centres[:, None]
    faces = (_BOX_F[None] + 8 * np.arange(m)[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                 dtype=np.float64)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]])
    return v, f


ICO_V, ICO_F = _icosphere()


def blobs(centres: np.ndarray, radii: np.ndarray, jitter: np.ndarray,
          roughness: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Irregular closed blobs (rocks): icosahedra with radii (M, 3) per axis and vertex
    jitter (M, 12) in [-1, 1]."""
    m = len(centres)
    if m == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    jitter = 1 + roughness * jitter[..., None]
    verts = centres[:, None] + ICO_V[None] * jitter * radii[:, None]
    faces = (ICO_F[None] + len(ICO_V) * np.arange(m)[:, None, None]).reshape(-1, 3)
    return verts.reshape(-1, 3), faces


THIN_RADIUS_M = 0.05


class Primitives:
    """Accumulates primitive parameters of many objects; ``to_mesh`` merges everything."""

    def __init__(self) -> None:
        self.seg: list[np.ndarray] = []      # rows (x0 y0 z0 x1 y1 z1 r0 r1)
        self.card: list[np.ndarray] = []     # rows (x y z size nx ny nz phase)
        self.box: list[np.ndarray] = []      # rows (cx cy cz sx sy sz yaw)
        self.blob: list[np.ndarray] = []     # rows (cx cy cz rx ry rz jitter x12)
        self.inst: list[np.ndarray] = []     # rows (library index, sx sy sz, yaw, x y z)
        self.meshes: list[tuple[np.ndarray, np.ndarray]] = []

    def add_segments(self, p0, p1, r0, r1) -> None:
        p0 = np.atleast_2d(p0)
        p1 = np.atleast_2d(p1)
        n = len(p0)
        self.seg.append(np.column_stack([p0, p1, np.broadcast_to(r0, n), np.broadcast_to(r1, n)]))

    def add_cards(self, centres, sizes, rng: np.random.Generator) -> None:
        """Foliage cards at centres (M, 3), random orientation drawn from ``rng``."""
        centres = np.atleast_2d(centres)
        m = len(centres)
        self.card.append(np.column_stack([centres, np.broadcast_to(sizes, m),
                                          rng.normal(size=(m, 3)),
                                          rng.uniform(0, 2 * np.pi, size=m)]))

    def add_boxes(self, centres, sizes, yaws) -> None:
        centres = np.atleast_2d(centres)
        n = len(centres)
        self.box.append(np.column_stack([centres, np.broadcast_to(sizes, (n, 3)),
                                         np.broadcast_to(yaws, n)]))

    def add_blobs(self, centres, radii, rng: np.random.Generator) -> None:
        """Rocks: jittered icosahedra at centres (M, 3), per-axis radii (M, 3)."""
        centres = np.atleast_2d(centres)
        m = len(centres)
        self.blob.append(np.column_stack([centres, np.broadcast_to(radii, (m, 3)),
                                          rng.uniform(-1, 1, size=(m, len(ICO_V)))]))

    def add_instance(self, index: int, scale: np.ndarray, yaw: float, origin: np.ndarray
                     ) -> None:
        """An instance of library mesh ``index`` scaled per axis, rotated by yaw, translated."""
        self.inst.append(np.concatenate([[index], scale, [yaw], origin])[None])

    def add_mesh(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        self.meshes.append((np.asarray(vertices, np.float64), np.asarray(faces, np.int64)))

    def rows(self) -> dict[str, np.ndarray]:
        """This object's primitive rows, concatenated per kind (raw meshes excluded)."""
        return {k: np.concatenate(getattr(self, k))
                for k in ('seg', 'card', 'box', 'blob', 'inst') if getattr(self, k)}

    def extend(self, rows: dict[str, np.ndarray]) -> None:
        """Append rows produced by ``rows()`` of another accumulator."""
        for k, v in rows.items():
            getattr(self, k).append(v)

    def to_mesh(self, library: list | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Merge everything; ``library`` holds (vertices, faces, ...) for the instances."""
        parts = list(self.meshes)
        if self.inst:
            for row in np.concatenate(self.inst):
                v, f = library[int(row[0])][:2]
                c, s = np.cos(row[4]), np.sin(row[4])
                local = v * row[1:4]
                xy = np.column_stack([c * local[:, 0] - s * local[:, 1],
                                      s * local[:, 0] + c * local[:, 1], local[:, 2]])
                parts.append((xy + row[5:8], f))
        if self.seg:
            s = np.concatenate(self.seg)
            thin = s[:, 6] < THIN_RADIUS_M  # twigs and branches: triangular prisms
            parts.append(cylinders(s[~thin, 0:3], s[~thin, 3:6], s[~thin, 6], s[~thin, 7]))
            parts.append(cylinders(s[thin, 0:3], s[thin, 3:6], s[thin, 6], s[thin, 7], sides=3))
        if self.card:
            c = np.concatenate(self.card)
            parts.append(cards(c[:, 0:3], c[:, 3], c[:, 4:7], c[:, 7]))
        if self.box:
            b = np.concatenate(self.box)
            parts.append(boxes(b[:, 0:3], b[:, 3:6], b[:, 6]))
        if self.blob:
            b = np.concatenate(self.blob)
            parts.append(blobs(b[:, 0:3], b[:, 3:6], b[:, 6:]))
        return merge(parts)


def merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate meshes; returns vertices (V, 3) float32, triangles (F, 3) uint32."""
    verts, faces, offset = [], [], 0
    for v, f in parts:
        if len(f) == 0:
            continue
        verts.append(np.asarray(v, np.float32))
        faces.append(np.asarray(f, np.int64) + offset)
        offset += len(v)
    if not verts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint32)
    return np.concatenate(verts), np.concatenate(faces).astype(np.uint32)
