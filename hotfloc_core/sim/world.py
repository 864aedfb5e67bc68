"""World layout (what stands where), its changes between sessions, and the ray-casting scene.

``build_world(preset, seed, tracks)`` places trees / undergrowth / logs / rocks (forest) or
buildings / poles / parked cars / street trees (urban) near the tracks. ``session_layout(world,
session)`` applies the months-apart changes cumulatively (falls, cuts, saplings, crown growth
and shedding, replaced undergrowth, moved cars). ``session_mesh`` / ``make_scene`` turn a layout
into triangles (map frame) and an ``open3d.t.geometry.RaycastingScene``.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field

import numpy as np

from hotfloc_core.sim.meshes import Primitives, merge
from hotfloc_core.sim.presets import SimPreset
from hotfloc_core.sim.terrain import Terrain, Track, track_distance
from hotfloc_core.sim.trees import (
    TreeSpec,
    add_log,
    add_rock,
    add_shrubs,
    add_tree,
    mtree_library,
)
from hotfloc_core.sim.urban import urban_layout, urban_meshes

log = logging.getLogger(__name__)


@dataclass
class World:
    """Static description of one world (session 0 state plus what changes derive from)."""

    preset: SimPreset
    seed: int
    tracks: list[Track]
    terrain: Terrain
    bounds: np.ndarray                                  # (xmin, ymin, xmax, ymax) metres
    trees: list[TreeSpec] = field(default_factory=list)
    logs: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))      # x, y, seed
    rocks: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))     # x, y, seed
    # buildings rows: cx cy sx sy height yaw seed
    buildings: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    poles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))     # x, y, yaw
    car_slots: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # x, y, yaw
    tree_cache: dict = field(default_factory=dict, repr=False)  # tree key -> primitive rows


@dataclass
class Layout:
    """One session's state of a world."""

    session: int
    trees: list[TreeSpec]
    shrubs: np.ndarray          # (M, 3) x, y, height
    cars: np.ndarray            # (M, 4) x, y, yaw, seed
    seed: int


def world_bounds(tracks: list[Track], margin: float) -> np.ndarray:
    pts = np.concatenate([t.points for t in tracks])
    return np.concatenate([pts.min(0) - margin, pts.max(0) + margin])


def _area_ha(bounds: np.ndarray) -> float:
    return float((bounds[2] - bounds[0]) * (bounds[3] - bounds[1]) / 1e4)


def _uniform(rng, n, bounds) -> np.ndarray:
    return rng.uniform(bounds[:2], bounds[2:], size=(int(n), 2))


def _tree_positions(rng: np.random.Generator, preset: SimPreset, bounds: np.ndarray
                    ) -> np.ndarray:
    w = preset.world
    if w.layout == 'rows':
        ang = rng.uniform(0, np.pi)
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        half = np.hypot(bounds[2] - bounds[0], bounds[3] - bounds[1]) / 2
        centre = (bounds[:2] + bounds[2:]) / 2
        u = np.arange(-half, half, w.row_spacing_m)
        v = np.arange(-half, half, w.tree_spacing_m)
        gu, gv = np.meshgrid(u, v, indexing='ij')
        local = np.column_stack([gu.ravel(), gv.ravel()])
        local += rng.normal(0.0, w.row_jitter_m, size=local.shape)
        xy = local @ R.T + centre
        xy = xy[rng.uniform(size=len(xy)) > 0.06]  # gaps: missing trees
        inside = np.all((xy >= bounds[:2]) & (xy <= bounds[2:]), axis=1)
        return xy[inside]
    n = rng.poisson(w.tree_density_per_ha * _area_ha(bounds))
    if w.layout == 'clustered':
        per = 7.0
        centres = _uniform(rng, max(1, rng.poisson(n / per)), bounds)
        counts = rng.poisson(per, size=len(centres))
        xy = np.repeat(centres, counts, axis=0) + rng.normal(0.0, 7.0, (int(counts.sum()), 2))
        return xy
    return _uniform(rng, n, bounds)


def _make_trees(rng: np.random.Generator, preset: SimPreset, xy: np.ndarray,
                terrain: Terrain, height_range=None) -> list[TreeSpec]:
    w = preset.world
    names, probs = w.species.normalised()
    species = rng.choice(names, size=len(xy), p=probs)
    h_lo, h_hi = height_range or w.height_m
    u = rng.uniform(0, 1, size=len(xy)) ** 0.8
    heights = h_lo + (h_hi - h_lo) * u
    r_lo, r_hi = w.trunk_radius_m
    radii = np.clip((r_lo + (r_hi - r_lo) * u) * rng.uniform(0.75, 1.25, size=len(xy)),
                    0.03, 1.0)
    if height_range is not None:
        radii = np.clip(heights * 0.012, 0.02, 0.08)
    lean = np.radians(np.abs(rng.normal(0.0, w.lean_std_deg, size=len(xy))))
    lean_az = rng.uniform(0, 2 * np.pi, size=len(xy))
    z = terrain.height(xy)
    seeds = rng.integers(1 << 62, size=len(xy))
    return [TreeSpec(float(x), float(y), float(zz), str(s), float(h), float(r), float(a),
                     float(le), int(sd), leaf_scale=w.leaf_scale)
            for (x, y), zz, s, h, r, a, le, sd in zip(xy, z, species, heights, radii, lean_az,
                                                      lean, seeds)]


def build_world(preset: SimPreset, seed: int, tracks: list[Track], terrain: Terrain) -> World:
    rng = np.random.default_rng([seed, 1])
    w = preset.world
    bounds = world_bounds(tracks, w.margin_m)
    world = World(preset, seed, tracks, terrain, bounds)
    if w.kind == 'urban':
        trees_xy = urban_layout(world, rng)
        if len(trees_xy):
            world.trees += _make_trees(rng, preset, trees_xy, terrain)
    xy = _tree_positions(rng, preset, bounds) if w.tree_density_per_ha > 0 or \
        w.layout == 'rows' else np.zeros((0, 2))
    if len(xy):
        d = track_distance(tracks, xy)
        xy = xy[(d > w.corridor_clearance_m) & (d < w.margin_m)]
        world.trees += _make_trees(rng, preset, xy, terrain)
    area = _area_ha(bounds)
    for name, density in (('logs', w.logs_per_ha), ('rocks', w.rocks_per_ha)):
        pts = _uniform(rng, rng.poisson(density * area), bounds)
        d = track_distance(tracks, pts) if len(pts) else np.zeros(0)
        pts = pts[(d > 1.6) & (d < w.margin_m)]
        setattr(world, name, np.column_stack([pts, rng.integers(1 << 31, size=len(pts))]))
    log.debug('world: %d trees, %d logs, %d rocks, %d buildings', len(world.trees),
              len(world.logs), len(world.rocks), len(world.buildings))
    return world


SEASONS = ('summer', 'autumn', 'winter', 'spring')
SEASON_LEAF_KEEP = {'summer': 1.0, 'autumn': 0.55, 'winter': 0.08, 'spring': 0.7}


def session_season(world: World, session: int) -> str:
    """Season of a session: sessions are ~3 months apart, the first one's season is random."""
    first = int(np.random.default_rng([world.seed, 77]).integers(4))
    return SEASONS[(first + session) % 4]


def session_layout(world: World, session: int) -> Layout:
    """The world as it is in ``session`` (changes applied cumulatively from session 1)."""
    c = world.preset.changes
    w = world.preset.world
    trees = copy.deepcopy(world.trees)
    area = _area_ha(world.bounds)
    for k in range(1, session + 1):
        rng = np.random.default_rng([world.seed, 100 + k])
        for t in trees:
            t.foliage_keep = 1.0
            if t.state != 'standing':
                continue
            u = rng.uniform()
            if u < c.p_fall:
                t.state = 'fallen'
            elif u < c.p_fall + c.p_cut:
                t.state = 'cut'
            t.crown_scale *= float(np.exp(rng.normal(0.0, c.crown_growth)))
            if rng.uniform() < c.p_shed:
                t.foliage_keep = c.shed_keep
        xy = _uniform(rng, rng.poisson(c.saplings_per_ha * area), world.bounds)
        if len(xy):
            d = track_distance(world.tracks, xy)
            xy = xy[(d > w.corridor_clearance_m) & (d < w.margin_m)]
            trees += _make_trees(rng, world.preset, xy, world.terrain, height_range=(1.2, 4.5))
    season = session_season(world, session)
    keep = SEASON_LEAF_KEEP[season]
    for t in trees:
        if t.species in ('broadleaf', 'mtree') and (t.seed % 1000) < 1000 * c.deciduous_fraction:
            t.foliage_keep *= keep
    rng = np.random.default_rng([world.seed, 200 + session])
    shrub_density = w.undergrowth_per_ha * (0.6 if season == 'winter' else 1.0)
    shrubs = _uniform(rng, rng.poisson(shrub_density * area), world.bounds)
    if len(shrubs):
        d = track_distance(world.tracks, shrubs)
        shrubs = shrubs[(d > 1.2) & (d < w.margin_m)]
    lo, hi = w.shrub_height_m
    shrubs = np.column_stack([shrubs, lo + (hi - lo) * rng.uniform(0, 1, len(shrubs)) ** 1.5])
    slots = world.car_slots
    cars = np.zeros((0, 4))
    if len(slots):
        base_rng = np.random.default_rng([world.seed, 300])
        occupied = base_rng.uniform(size=len(slots)) < 0.5
        if session > 0:
            moved = rng.uniform(size=len(slots)) < c.p_car_moved
            occupied = np.where(moved, rng.uniform(size=len(slots)) < 0.5, occupied)
        sel = slots[occupied]
        cars = np.column_stack([sel, rng.integers(1 << 31, size=len(sel))])
    return Layout(session, trees, shrubs, cars, world.seed)


def session_mesh(world: World, layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of a session (terrain + objects): vertices (V, 3) float32, faces (F, 3) uint32."""
    p = Primitives()
    w = world.preset.world
    for t in layout.trees:
        key = (t.seed, t.state, round(t.crown_scale, 6), round(t.foliage_keep, 6),
               t.leaf_scale)
        cached = world.tree_cache.get(key)
        if cached is None:
            q = Primitives()
            add_tree(q, t, w.crown_density)
            cached = q.rows()
            world.tree_cache[key] = cached
        p.extend(cached)
    terrain = world.terrain
    rng = np.random.default_rng([world.seed, 400 + layout.session])
    if len(layout.shrubs):
        z = terrain.height(layout.shrubs[:, :2])
        add_shrubs(p, rng, np.column_stack([layout.shrubs[:, :2], z]), layout.shrubs[:, 2])
    if w.grass_per_m2 > 0:
        b = world.bounds
        season = session_season(world, layout.session)
        n = rng.poisson(w.grass_per_m2 * (0.5 if season == 'winter' else 1.0)
                        * (b[2] - b[0]) * (b[3] - b[1]))
        xy = _uniform(rng, n, b)
        d = track_distance(world.tracks, xy) if len(xy) else np.zeros(0)
        xy = xy[(d > 0.4) & (d < w.margin_m)]
        z = terrain.height(xy) + rng.uniform(0.0, 0.3, size=len(xy))
        p.add_cards(np.column_stack([xy, z]), rng.uniform(0.1, 0.25, size=len(xy)), rng)
    if len(world.logs):
        z = terrain.height(world.logs[:, :2])
        for (x, y, sd), zz in zip(world.logs, z):
            add_log(p, np.random.default_rng(int(sd)), x, y, zz, terrain.height)
    if len(world.rocks):
        z = terrain.height(world.rocks[:, :2])
        for (x, y, sd), zz in zip(world.rocks, z):
            add_rock(p, np.random.default_rng(int(sd)), x, y, zz)
    urban_meshes(p, world, layout)
    verts, faces = terrain.mesh(world.bounds, w.margin_m + 5.0)
    library = mtree_library() if p.inst else None
    return merge([(verts, faces), p.to_mesh(library)])


def make_scene(vertices: np.ndarray, faces: np.ndarray):
    """open3d RaycastingScene of one triangle mesh (vertices float32, faces uint32)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    return scene
