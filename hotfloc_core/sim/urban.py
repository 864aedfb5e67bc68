"""Urban layout and meshes: buildings along the streets, street-light poles, parked cars."""

from __future__ import annotations

import numpy as np

from hotfloc_core.sim.meshes import Primitives
from hotfloc_core.sim.terrain import track_distance


def urban_layout(world, rng: np.random.Generator) -> np.ndarray:
    """Fill ``world.buildings``, ``poles`` and ``car_slots`` along the street tracks; returns
    street-tree positions (M, 2) for the caller to plant."""
    w = world.preset.world
    clear = w.corridor_clearance_m
    buildings, poles, slots, trees_xy = [], [], [], []
    for ti, tr in enumerate(world.tracks):
        L = tr.length
        main = ti == 0

        def along(per_km, offset, jitter=0.0, tr=tr, L=L):
            if per_km <= 0:
                return np.zeros((0, 2)), np.zeros(0)
            s = np.arange(rng.uniform(0, 1000 / per_km), L, 1000 / per_km)
            s = s + rng.uniform(-jitter, jitter, size=len(s))
            side = np.where(np.arange(len(s)) % 2 == 0, 1.0, -1.0)
            xy, t = tr.at(s)
            n = np.column_stack([-t[:, 1], t[:, 0]])
            return xy + (side * offset)[:, None] * n, np.arctan2(t[:, 1], t[:, 0])

        for side in (1.0, -1.0):
            s = 0.0
            while s < L and w.buildings_per_km > 0:
                width = rng.uniform(8.0, 25.0)
                depth = rng.uniform(8.0, 20.0)
                setback = clear + rng.uniform(2.0, 6.0)
                xy, t = tr.at(np.array([s + width / 2]))
                n = np.array([-t[0, 1], t[0, 0]])
                c = xy[0] + side * (setback + depth / 2) * n
                yaw = np.arctan2(t[0, 1], t[0, 0])
                if rng.uniform() < min(1.0, w.buildings_per_km / 50):
                    buildings.append([c[0], c[1], width, depth, rng.uniform(4.0, 24.0), yaw,
                                      rng.integers(1 << 31)])
                s += width + rng.uniform(1.0, 8.0)
        if not main:
            continue
        pxy, pyaw = along(w.poles_per_km, clear - 0.5, 3.0)
        poles += [[x, y, a] for (x, y), a in zip(pxy, pyaw)]
        cxy, cyaw = along(w.cars_per_km * 2, clear - 1.8, 1.0)
        slots += [[x, y, a] for (x, y), a in zip(cxy, cyaw)]
        txy, _ = along(w.street_trees_per_km, clear - 0.2, 4.0)
        trees_xy += list(txy)
    b = np.array(buildings).reshape(-1, 7)
    if len(b):
        # Drop buildings that reach into any street (corners and centre checked).
        keep = []
        for row in b:
            c, s = np.cos(row[5]), np.sin(row[5])
            R = np.array([[c, -s], [s, c]])
            corners = np.array([[sx, sy] for sx in (-0.5, 0, 0.5) for sy in (-0.5, 0, 0.5)])
            pts = (corners * row[2:4]) @ R.T + row[:2]
            keep.append(track_distance(world.tracks, pts).min() > clear + 1.0)
        b = b[np.array(keep)]
        # Drop overlapping buildings (greedy, by centre distance).
        kept = []
        for row in b:
            if all(np.hypot(*(row[:2] - k[:2])) > 0.5 * (max(row[2:4]) + max(k[2:4]))
                   for k in kept):
                kept.append(row)
        b = np.array(kept).reshape(-1, 7)
    world.buildings = b
    world.poles = np.array(poles).reshape(-1, 3)
    world.car_slots = np.array(slots).reshape(-1, 3)
    if not trees_xy:
        return np.zeros((0, 2))
    xy = np.array(trees_xy)
    return xy[track_distance(world.tracks, xy) > clear - 1.0]


def urban_meshes(p: Primitives, world, layout) -> None:
    """Buildings (+ roof structures), street-light poles and the session's parked cars."""
    terrain = world.terrain
    if len(world.buildings):
        b = world.buildings
        z = terrain.height(b[:, :2])
        # Buildings sit on the lowest ground under their footprint: sink them 1 m.
        p.add_boxes(np.column_stack([b[:, :2], z + b[:, 4] / 2 - 1.0]),
                    np.column_stack([b[:, 2], b[:, 3], b[:, 4] + 2.0]), b[:, 5])
        for row, zz in zip(b, z):
            r = np.random.default_rng(int(row[6]))
            k = int(r.integers(0, 4))  # roof structures
            if k:
                off = r.uniform(-0.35, 0.35, size=(k, 2)) * row[2:4]
                c, s = np.cos(row[5]), np.sin(row[5])
                off = off @ np.array([[c, s], [-s, c]])
                sz = r.uniform(1.0, 4.0, size=(k, 3))
                p.add_boxes(np.column_stack([row[:2] + off, zz + row[4] + sz[:, 2] / 2]), sz,
                            np.full(k, row[5]))
    if len(world.poles):
        q = world.poles
        z = terrain.height(q[:, :2])
        h = 7.0
        base = np.column_stack([q[:, :2], z - 0.2])
        top = np.column_stack([q[:, :2], z + h])
        p.add_segments(base, top, 0.14, 0.09)
        # Arm towards the street (poles alternate sides, so towards the nearest track point).
        tr = world.tracks[0]
        _, idx = tr.tree.query(q[:, :2])
        towards = tr.points[idx] - q[:, :2]
        towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-6)
        arm_end = top + np.column_stack([towards * 1.8, np.full(len(q), 0.3)])
        p.add_segments(top - np.array([0, 0, 0.3]), arm_end, 0.05, 0.05)
        p.add_boxes(arm_end - np.array([0, 0, 0.15]), np.array([0.7, 0.35, 0.2]),
                    np.arctan2(towards[:, 1], towards[:, 0]))
    if len(layout.cars):
        cars = layout.cars
        z = terrain.height(cars[:, :2])
        n = len(cars)
        r = np.random.default_rng([layout.seed, 500 + layout.session])
        length = r.uniform(3.8, 5.2, n)
        width = r.uniform(1.7, 2.0, n)
        body_h = r.uniform(0.6, 0.9, n)
        p.add_boxes(np.column_stack([cars[:, :2], z + 0.3 + body_h / 2]),
                    np.column_stack([length, width, body_h]), cars[:, 2])
        cab_h = r.uniform(0.5, 0.9, n)
        p.add_boxes(np.column_stack([cars[:, :2], z + 0.3 + body_h + cab_h / 2]),
                    np.column_stack([length * 0.55, width * 0.9, cab_h]), cars[:, 2])
