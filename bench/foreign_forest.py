"""Forests from an independent generator, through the public CLI as an outside user runs it.

The project is judged on forests from a generator it does not see. This bench builds such
forests with its own code (``bench/_foreign_world.py``: other tree models, terrain, clutter;
nothing shared with ``hotfloc_core.sim`` but open3d's ray caster), its own sensor models and
bag layouts (Velodyne- and Ouster-style PointCloud2 fields with padding, ground truth as
nav_msgs/Odometry on ``/ground_truth``, drifting ``/odom`` in some scenarios, none in
others), seasons (a leaf-on map, leaf-off queries), a changed stand (trees felled, saplings),
revisits offset sideways or driven the other way, and map / query sensors that differ. Then it
runs ``hotfloc build-map`` on session 0 and ``hotfloc evaluate --json`` on session 1, exactly
as the CLI contract says, and prints what the node would publish.

    .venv/bin/python bench/foreign_forest.py [--set default|solid_state|all] [--only NAME,...]
        [--no-peers] [--fresh] [--out bench_out/foreign] [--submaps 36] [--margin 45]
        [--seed-offset 0] [--reuse] [--every N] [--weights W]

``--set solid_state``: Livox-style non-repetitive scans (a 70-deg forward Avia, a 360-deg
Mid-360 that looks mostly up; livox_ros_driver2 point layout) as map and / or query sensor;
``--set snow``: leaf-off queries over 0.4-0.5 m of snow (shrubs and logs buried);
``--set handheld``: a walker's roll / pitch swing of 8-12 deg in both sessions;
``--set steep``: 8-14 m of terrain relief;
``--set offset``: revisits up to 6 / 10 m to either side of the mapped line.

``--every 3`` evaluates every 3rd query only, the sparse input a robot that publishes submaps
12 m apart gives the odometry gate (use another --out; the worlds can be links to a full run's).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _foreign_world as fw  # noqa: E402
from _speed_probe import load_and_probe_text  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
HOTFLOC = [sys.executable, '-m', 'hotfloc_ros.cli']
SUBMAPS = 36


@dataclass(frozen=True)
class Sensor:
    """A LiDAR: beam elevations (deg), azimuth steps per turn, range limits (m), range noise (m),
    dropout and the PointCloud2 layout its driver publishes. ``pattern`` 'grid' = a spinning
    multi-beam head (beams x azimuth steps); 'random' = a non-repetitive solid-state scan
    (Livox style): ``rays`` directions per sweep drawn anew each sweep within the horizontal
    field of view ``hfov_deg`` (centred on x forward) and the elevation span of
    ``elevations_deg``."""

    name: str
    elevations_deg: tuple
    azimuth_steps: int
    max_range_m: float
    noise_m: float
    dropout: float
    layout: str              # velodyne | ouster | livox
    pattern: str = 'grid'
    hfov_deg: float = 360.0
    rays: int = 0


def _uniform(lo, hi, n):
    return tuple(np.linspace(lo, hi, n).round(3))


SENSORS = {
    'vlp16': Sensor('vlp16', _uniform(-15, 15, 16), 1800, 100.0, 0.03, 0.05, 'velodyne'),
    'vlp32c': Sensor('vlp32c', tuple(np.concatenate([np.linspace(-25, -6, 8),
                                                     np.linspace(-5, 3, 20),
                                                     np.linspace(4, 15, 4)]).round(3)),
                     1800, 200.0, 0.03, 0.03, 'velodyne'),
    'hdl32': Sensor('hdl32', _uniform(-30.67, 10.67, 32), 2170, 100.0, 0.02, 0.05, 'velodyne'),
    'os1_64': Sensor('os1_64', _uniform(-22.5, 22.5, 64), 1024, 120.0, 0.015, 0.02, 'ouster'),
    'os0_128': Sensor('os0_128', _uniform(-45, 45, 128), 1024, 50.0, 0.02, 0.02, 'ouster'),
    # solid-state, non-repetitive: Livox Avia (70.4 x 77.2 deg, forward) and Mid-360 (360 x
    # -7..52 deg), ~24k / 20k points per 0.1 s sweep
    'avia': Sensor('avia', (-38.6, 38.6), 0, 190.0, 0.02, 0.02, 'livox', 'random', 70.4,
                   24000),
    'mid360': Sensor('mid360', (-7.0, 52.0), 0, 70.0, 0.02, 0.02, 'livox', 'random', 360.0,
                     20000),
}


@dataclass(frozen=True)
class Scenario:
    name: str
    seed: int
    species: dict
    stems_per_ha: float
    pattern: str                      # poisson | clustered | rows
    map_sensor: str
    query_sensor: str
    window_m: float                   # travel accumulated into one submap (0 = one sweep)
    query_season: str = 'summer'      # winter = deciduous leaves off; snow = also snow_m
    reverse: bool = False             # queries driven the other way
    lateral_m: float = 1.5            # query path offset sideways (max)
    odometry: bool = True
    relief_m: float = 2.0
    shrubs_per_ha: float = 150.0
    change: float = 0.05              # fraction of trees felled between sessions
    height_m: tuple = (1.2, 1.8)      # sensor height above ground, map / query
    extra: dict = field(default_factory=dict)
    snow_m: float = 0.0               # query_season 'snow': mean snow depth over the ground
    sway_deg: float = 0.0             # hand-held / backpack: roll and pitch swing (both sessions)


SCENARIOS = [
    Scenario('boreal_vlp16', 101, {'spruce': 0.6, 'birch': 0.3, 'snag': 0.1}, 700, 'poisson',
             'vlp16', 'vlp16', 6.0),
    Scenario('broadleaf_winter_os64', 102, {'oak': 0.5, 'birch': 0.4, 'snag': 0.1}, 350,
             'clustered', 'os1_64', 'os1_64', 4.0, query_season='winter', reverse=True),
    Scenario('dense_mixed_hdl32_scan', 103, {'spruce': 0.4, 'birch': 0.3, 'oak': 0.2,
                                             'snag': 0.1}, 1100, 'poisson', 'hdl32', 'hdl32',
             0.0, odometry=False, height_m=(1.0, 1.3)),
    Scenario('savanna_os0', 104, {'oak': 0.7, 'snag': 0.3}, 110, 'clustered', 'os0_128',
             'os0_128', 0.0, shrubs_per_ha=400, relief_m=4.0),
    Scenario('spruce_rows_cross_sensor', 105, {'spruce': 1.0}, 900, 'rows', 'vlp32c', 'vlp16',
             5.0, lateral_m=1.0, height_m=(1.8, 1.0)),
    # the hardest mix: a long route (a larger map), leaf-off queries from another sensor,
    # driven the other way and further off the mapped line
    Scenario('mixed_winter_long', 106, {'spruce': 0.3, 'birch': 0.35, 'oak': 0.25, 'snag': 0.1},
             600, 'clustered', 'os1_64', 'vlp16', 4.0, query_season='winter', reverse=True,
             lateral_m=2.0, change=0.1, extra={'submaps': 90}),
]

# Solid-state sensors (``--set solid_state``; not in the default six, whose table the docs
# quote): a forward-looking 70 deg field of view and a 360 deg head that looks mostly up.
SOLID_STATE = [
    Scenario('conifer_avia', 107, {'spruce': 0.7, 'birch': 0.3}, 650, 'poisson', 'avia',
             'avia', 8.0),
    Scenario('mixed_mid360', 108, {'oak': 0.4, 'birch': 0.3, 'spruce': 0.3}, 450, 'clustered',
             'mid360', 'mid360', 4.0, lateral_m=2.0),
    Scenario('mid360_map_avia_query', 109, {'spruce': 0.5, 'oak': 0.3, 'snag': 0.2}, 550,
             'poisson', 'mid360', 'avia', 8.0),
    Scenario('os64_map_avia_query', 110, {'spruce': 0.4, 'birch': 0.4, 'snag': 0.2}, 600,
             'clustered', 'os1_64', 'avia', 8.0),
    # one 0.1-s sweep per submap, no accumulation (map and queries)
    Scenario('avia_single_sweeps', 113, {'spruce': 0.5, 'birch': 0.3, 'oak': 0.2}, 600,
             'poisson', 'avia', 'avia', 0.0),
]
# Snow (``--set snow``): leaf-off queries over a snow layer that raises the ground by
# ``snow_m`` (drifts +-30 %) and buries shrubs and logs; the robot drives on the snow.
SNOW = [
    Scenario('boreal_snow_vlp16', 111, {'spruce': 0.6, 'birch': 0.3, 'snag': 0.1}, 700,
             'poisson', 'vlp16', 'vlp16', 6.0, query_season='snow', snow_m=0.5),
    Scenario('mixed_snow_os64_reverse', 112, {'oak': 0.4, 'birch': 0.3, 'spruce': 0.3}, 450,
             'clustered', 'os1_64', 'os1_64', 4.0, query_season='snow', reverse=True,
             snow_m=0.4),
]
# Hand-held / backpack scanning (``--set handheld``): a walker's roll and pitch swing of up to
# ``sway_deg`` in both sessions, lower sensor, short accumulation.
HANDHELD = [
    Scenario('handheld_spruce_vlp16', 121, {'spruce': 0.7, 'birch': 0.2, 'snag': 0.1}, 800,
             'poisson', 'vlp16', 'vlp16', 4.0, height_m=(1.3, 1.1), sway_deg=12.0),
    Scenario('backpack_broadleaf_os64', 122, {'oak': 0.5, 'birch': 0.5}, 400, 'clustered',
             'os1_64', 'os1_64', 6.0, height_m=(1.8, 1.7), sway_deg=8.0, lateral_m=2.0),
]
# Steep ground (``--set steep``): 8-14 m of relief over 15-90 m wavelengths (hillsides,
# gullies; the default scenarios have 2-4 m).
STEEP = [
    Scenario('steep_spruce_os64', 131, {'spruce': 0.8, 'snag': 0.2}, 600, 'poisson', 'os1_64',
             'os1_64', 4.0, relief_m=8.0),
    Scenario('gully_mixed_vlp16_reverse', 132, {'oak': 0.3, 'birch': 0.3, 'spruce': 0.4}, 500,
             'clustered', 'vlp16', 'vlp16', 6.0, relief_m=14.0, reverse=True),
]
# Revisits far off the mapped line (``--set offset``): the query path swings up to
# ``lateral_m`` to either side (a parallel trail, the other side of a stand; the default
# scenarios stay within 1-2 m), so many queries have no map submap within 3 m.
OFFSET = [
    Scenario('offset6_boreal_vlp16', 141, {'spruce': 0.6, 'birch': 0.3, 'snag': 0.1}, 700,
             'poisson', 'vlp16', 'vlp16', 6.0, lateral_m=6.0),
    Scenario('offset10_broadleaf_os64_reverse', 142, {'oak': 0.5, 'birch': 0.3, 'spruce': 0.2},
             450, 'clustered', 'os1_64', 'os1_64', 4.0, reverse=True, lateral_m=10.0),
]
SCENARIO_SETS = {'default': SCENARIOS, 'solid_state': SOLID_STATE, 'snow': SNOW,
                 'handheld': HANDHELD, 'steep': STEEP, 'offset': OFFSET,
                 'all': SCENARIOS + SOLID_STATE + SNOW + HANDHELD + STEEP + OFFSET}


class SnowSurface:
    """The ground under ``depth_m`` of snow with gentle drifts: z(x, y) = terrain + depth."""

    mesh = fw.Terrain.mesh

    def __init__(self, terrain: fw.Terrain, depth_m: float, seed: int) -> None:
        rng = np.random.default_rng([seed, 31])
        self.terrain, self.depth = terrain, depth_m
        self.k = rng.normal(0, 2 * np.pi / 12.0, (3, 2))
        self.phi = rng.uniform(0, 2 * np.pi, 3)

    def z(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(xy)
        drift = np.sin(xy @ self.k.T + self.phi).mean(1)
        return self.terrain.z(xy) + self.depth * (1.0 + 0.3 * drift)


def snow_covered(sc: Scenario, session: int) -> bool:
    """``session`` is the query session of a snow scenario."""
    return bool(session) and sc.query_season == 'snow' and sc.snow_m > 0


def ground(world, sc: Scenario, session: int):
    """The surface the robot drives on and the scanner sees in ``session``."""
    if snow_covered(sc, session):
        return SnowSurface(world.terrain, sc.snow_m, sc.seed)
    return world.terrain


# ---------------------------------------------------------------- world and sessions
def path_points(rng, length_m: float, step: float = 0.1) -> np.ndarray:
    """(n, 2) a smooth random path: heading as a smoothed random walk."""
    n = int(length_m / step) + 1
    turn = np.convolve(rng.normal(0, 0.02, n), np.ones(80) / 80, mode='same') * 8
    heading = rng.uniform(0, 2 * np.pi) + np.cumsum(turn)
    return np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1) * step, 0)


def stem_positions(rng, sc: Scenario, lo, hi) -> np.ndarray:
    area_ha = np.prod(hi - lo) / 1e4
    n = rng.poisson(sc.stems_per_ha * area_ha)
    if sc.pattern == 'rows':
        sx, sy = 3.0 * rng.uniform(0.9, 1.2), 3.6 * rng.uniform(0.9, 1.2)
        ang = rng.uniform(0, np.pi)
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        span = np.linalg.norm(hi - lo)
        g = np.stack(np.meshgrid(np.arange(-span, span, sx), np.arange(-span, span, sy)),
                     -1).reshape(-1, 2) @ R.T + (lo + hi) / 2
        g = g[np.all((g >= lo) & (g <= hi), 1)]
        g = g + rng.normal(0, 0.3, g.shape)
        return g[rng.uniform(size=len(g)) > 0.08]          # some rows have gaps
    if sc.pattern == 'clustered':     # Thomas process
        parents = lo + rng.uniform(size=(max(n // 6, 1), 2)) * (hi - lo)
        kids = parents[rng.integers(0, len(parents), n)] + rng.normal(0, 6.0, (n, 2))
        return kids[np.all((kids >= lo) & (kids <= hi), 1)]
    return lo + rng.uniform(size=(n, 2)) * (hi - lo)


@dataclass
class World:
    terrain: fw.Terrain
    stems: np.ndarray          # (n, 2)
    kinds: list
    tree_seeds: np.ndarray
    clutter: list              # (kind, xy, seed)
    path: np.ndarray           # (n, 2) centre line, 0.1 m steps
    lo: np.ndarray
    hi: np.ndarray


def make_world(sc: Scenario, length_m: float, margin_m: float = 45.0) -> World:
    """The scenario's world around a path of ``length_m`` (``margin_m`` of forest each side)."""
    rng = np.random.default_rng(sc.seed)
    path = path_points(rng, length_m)
    lo, hi = path.min(0) - margin_m, path.max(0) + margin_m
    terrain = fw.Terrain(rng, sc.relief_m)
    stems = stem_positions(rng, sc, lo, hi)
    d_path = np.min(np.linalg.norm(stems[:, None, :] - path[None, ::20], axis=2), 1)
    stems = stems[d_path > 1.5]                         # a track the robot can drive
    names, p = zip(*sc.species.items())
    kinds = list(rng.choice(names, len(stems), p=np.array(p) / sum(p)))
    area_ha = np.prod(hi - lo) / 1e4
    clutter = []
    for kind, per_ha in (('shrub', sc.shrubs_per_ha), ('log', 25.0), ('boulder', 15.0)):
        xy = lo + rng.uniform(size=(rng.poisson(per_ha * area_ha), 2)) * (hi - lo)
        d = np.min(np.linalg.norm(xy[:, None, :] - path[None, ::20], axis=2), 1)
        clutter += [(kind, q, int(s)) for q, s in zip(xy[d > 1.2],
                                                     rng.integers(0, 2 ** 31, len(xy)))]
    return World(terrain, stems, kinds, rng.integers(0, 2 ** 31, len(stems)), clutter, path,
                 lo, hi)


def session_mesh(world: World, sc: Scenario, session: int) -> tuple[np.ndarray, np.ndarray]:
    """The world as it is in ``session``: session 1 has felled trees, saplings, its season."""
    rng = np.random.default_rng([sc.seed, 77, session])
    leaf_on = session == 0 or sc.query_season not in ('winter', 'snow')
    snow = snow_covered(sc, session)
    mesh = fw.Mesh()
    ground(world, sc, session).mesh(world.lo, world.hi, mesh)
    felled = rng.uniform(size=len(world.stems)) < (sc.change if session else 0.0)
    for xy, kind, seed, gone in zip(world.stems, world.kinds, world.tree_seeds, felled):
        base = np.append(xy, world.terrain.z(xy)[0] - 0.2)
        trng = np.random.default_rng(int(seed))          # the same tree in both sessions
        if gone:
            fw.frustum(mesh, base, base + [0, 0, 0.5], 0.25, 0.25, 8)   # a stump
            continue
        deciduous_leaves = leaf_on or kind not in fw.DECIDUOUS
        fw.TREES[kind](mesh, base, trng, leaf_on=deciduous_leaves)
    if session:
        for xy in world.lo + rng.uniform(size=(int(len(world.stems) * sc.change), 2)) * \
                (world.hi - world.lo):
            fw.birch(mesh, np.append(xy, world.terrain.z(xy)[0]), rng, leaf_on, scale=0.35)
    for kind, xy, seed in world.clutter:
        if snow and kind in ('shrub', 'log'):
            continue                                     # buried
        crng = np.random.default_rng([seed, session])    # shrubs regrow a little differently
        base = np.append(xy, world.terrain.z(xy)[0])
        if kind == 'shrub':
            fw.shrub(mesh, base, crng, leaf_on)
        elif kind == 'log':
            fw.log_(mesh, base, np.random.default_rng(seed), world.terrain)
        else:
            fw.boulder(mesh, base - [0, 0, 0.3], np.random.default_rng(seed))
    return mesh.arrays()


def session_trajectory(world: World, sc: Scenario, session: int, step: float = 0.1):
    """(T_map_body (n, 4, 4), travel (n,) m) at 0.1 m steps: session 1 offset sideways by a
    slowly varying amount (and reversed when the scenario says so)."""
    rng = np.random.default_rng([sc.seed, 5, session])
    xy = world.path.copy()
    tangent = np.gradient(xy, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    if session:
        off = sc.lateral_m * np.sin(np.linspace(0, rng.uniform(2, 5), len(xy)) +
                                    rng.uniform(0, 6.3))
        xy = xy + normal * off[:, None]
        if sc.reverse:
            xy, tangent = xy[::-1], -tangent[::-1]
    height = sc.height_m[min(session, 1)]
    n = len(xy)
    T = np.tile(np.eye(4), (n, 1, 1))
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0])
    roll = np.convolve(rng.normal(0, 0.03, n), np.ones(30) / 30, 'same') * 4
    pitch = np.convolve(rng.normal(0, 0.03, n), np.ones(30) / 30, 'same') * 4
    if sc.sway_deg:      # a walker's gait (~1.4 m per stride) plus a slow lean
        s_m = np.arange(n) * step
        for angle, stride in ((roll, 1.4), (pitch, 0.7)):
            slow = np.convolve(rng.normal(0, 1.0, n), np.ones(40) / 40, 'same') * 6
            angle += np.radians(sc.sway_deg) * (
                0.6 * np.sin(2 * np.pi * s_m / stride + rng.uniform(0, 6.3)) +
                0.4 * np.clip(slow, -1, 1))
    for i in range(n):
        cy, sy, cp, sp, cr, sr = (np.cos(yaw[i]), np.sin(yaw[i]), np.cos(pitch[i]),
                                  np.sin(pitch[i]), np.cos(roll[i]), np.sin(roll[i]))
        T[i, :3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ \
            np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ \
            np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    T[:, :2, 3] = xy
    T[:, 2, 3] = ground(world, sc, session).z(xy) + height
    return T, np.arange(n) * step


def scan(scene, sensor: Sensor, T_map_sensor: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """-> (points (N, 3) float32 sensor frame, ring (N,) uint16)."""
    import open3d as o3d

    el = np.radians(np.asarray(sensor.elevations_deg))
    if sensor.pattern == 'random':
        half = np.radians(sensor.hfov_deg) / 2
        a = rng.uniform(-half, half, sensor.rays)
        # uniform over the sphere's band between the elevation limits
        e = np.arcsin(rng.uniform(np.sin(el.min()), np.sin(el.max()), sensor.rays))
        ring = rng.integers(0, 6, sensor.rays)           # Livox: 6 emitter lines
    else:
        az = np.arange(sensor.azimuth_steps) * 2 * np.pi / sensor.azimuth_steps + \
            rng.uniform(0, 0.01)
        e, a = np.meshgrid(el, az, indexing='ij')
        ring = np.broadcast_to(np.arange(len(el))[:, None], e.shape).ravel()
    d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    keep = rng.uniform(size=len(d)) >= sensor.dropout
    d, ring = d[keep], ring[keep]
    rays = np.empty((len(d), 6), np.float32)
    rays[:, :3] = T_map_sensor[:3, 3]
    rays[:, 3:] = d @ T_map_sensor[:3, :3].T
    t = scene.cast_rays(o3d.core.Tensor(rays))['t_hit'].numpy()
    t = t + rng.normal(0, sensor.noise_m, len(t))
    ok = np.isfinite(t) & (t > 0.8) & (t < sensor.max_range_m)
    return (d[ok] * t[ok, None]).astype(np.float32), ring[ok].astype(np.uint16)


def voxel_keep(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per voxel."""
    key = np.floor(points / voxel).astype(np.int64)
    _, idx = np.unique(key, axis=0, return_index=True)
    return np.sort(idx)


def simulate(world: World, sc: Scenario, session: int, num_submaps: int, spacing_m: float,
             progress: bool = False):
    """-> (clouds [(points, ring)], T_map_body (m, 4, 4), stamps_ns, odom (n, 4, 4), odom stamps,
    (travel stamps))."""
    import open3d as o3d

    verts, faces = session_mesh(world, sc, session)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(verts.astype(np.float32)),
                        o3d.core.Tensor(faces.astype(np.uint32)))
    sensor = SENSORS[sc.map_sensor if session == 0 else sc.query_sensor]
    T, travel = session_trajectory(world, sc, session)
    rng = np.random.default_rng([sc.seed, 9, session])
    t0 = 1_700_000_000 * 10 ** 9 + session * 86_400 * 10 ** 9 * 90
    stamps = t0 + (travel * 1e9).astype(np.int64)            # 1 m/s
    first = sc.window_m / 2 + 1.0 + rng.uniform(0, spacing_m)
    centres = np.searchsorted(travel, first + spacing_m * np.arange(num_submaps))
    centres = centres[centres < len(travel) - int(sc.window_m / 0.2) - 2]
    clouds = []
    todo = centres
    if progress:
        from tqdm import tqdm
        todo = tqdm(centres, desc=f'{sc.name} session {session}', unit='submap', leave=False)
    for c in todo:
        if sc.window_m <= 0:
            pts, ring = scan(scene, sensor, T[c], rng)
        else:
            half = int(sc.window_m / 2 / 0.1)
            parts, rings = [], []
            T_c_map = np.linalg.inv(T[c])
            for i in range(c - half, c + half + 1, 5):         # a sweep every 0.5 m
                p, r = scan(scene, sensor, T[i], rng)
                jitter = np.eye(4)
                jitter[:3, 3] = rng.normal(0, 0.02, 3)
                M = T_c_map @ T[i] @ jitter
                parts.append(p @ M[:3, :3].T.astype(np.float32) + M[:3, 3].astype(np.float32))
                rings.append(r)
            pts, ring = np.concatenate(parts), np.concatenate(rings)
            keep = voxel_keep(pts, 0.08)
            pts, ring = pts[keep], ring[keep]
        clouds.append((pts, ring))
    odom = drift(T, rng) if sc.odometry else None
    return clouds, T[centres], stamps[centres], odom, stamps


def drift(T: np.ndarray, rng) -> np.ndarray:
    """Odometry (n, 4, 4): the true increments with 1 % scale error and a slow yaw drift."""
    out = np.empty_like(T)
    out[0] = np.eye(4)
    scale = 1.0 + rng.normal(0, 0.01)
    yaw_rate = rng.normal(0, np.radians(0.05))                 # per 0.1 m step
    for i in range(1, len(T)):
        inc = np.linalg.solve(T[i - 1], T[i])
        inc[:3, 3] *= scale
        c, s = np.cos(yaw_rate), np.sin(yaw_rate)
        inc[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ inc[:3, :3]
        out[i] = out[i - 1] @ inc
    return out


# ---------------------------------------------------------------- bags
# PointField datatype of each numpy field format the layouts use
POINTFIELD_TYPES = {'|u1': 2, '<u2': 4, '<u4': 6, '<f4': 7, '<f8': 8}
# driver layouts: (numpy dtype of one point, frame_id)
LAYOUTS = {
    # Velodyne: x y z intensity (float32), ring (uint16), time (float32), 22-byte points
    'velodyne': (np.dtype({'names': ['x', 'y', 'z', 'intensity', 'ring', 'time'],
                           'formats': ['<f4', '<f4', '<f4', '<f4', '<u2', '<f4'],
                           'offsets': [0, 4, 8, 12, 16, 18], 'itemsize': 22}), 'velodyne'),
    # Ouster: padding after z, 48-byte points
    'ouster': (np.dtype({'names': ['x', 'y', 'z', 'intensity', 't', 'reflectivity', 'ring',
                                   'ambient', 'range'],
                         'formats': ['<f4', '<f4', '<f4', '<f4', '<u4', '<u2', '<u2', '<u2',
                                     '<u4'],
                         'offsets': [0, 4, 8, 16, 20, 24, 26, 28, 32], 'itemsize': 48}),
               'os_sensor'),
    # livox_ros_driver2 PointXYZRTLT: x y z reflectivity (float32), tag, line (uint8),
    # timestamp (float64), 26-byte points
    'livox': (np.dtype({'names': ['x', 'y', 'z', 'intensity', 'tag', 'line', 'timestamp'],
                        'formats': ['<f4', '<f4', '<f4', '<f4', 'u1', 'u1', '<f8'],
                        'offsets': [0, 4, 8, 12, 16, 17, 18], 'itemsize': 26}), 'livox_frame'),
}


def _cloud_msg(ts, pts: np.ndarray, ring: np.ndarray, stamp: int, layout: str):
    t = ts.types
    F = t['sensor_msgs/msg/PointField']
    n = len(pts)
    intensity = np.clip(np.linalg.norm(pts, axis=1) * 3, 0, 255).astype(np.float32)
    dt, frame = LAYOUTS[layout]
    fields = [F(name=name, offset=dt.fields[name][1],
                datatype=POINTFIELD_TYPES[dt.fields[name][0].str], count=1)
              for name in dt.names]
    rec = np.zeros(n, dt)
    rec['x'], rec['y'], rec['z'] = pts[:, 0], pts[:, 1], pts[:, 2]
    rec['intensity'] = intensity
    rec['ring' if 'ring' in dt.names else 'line'] = ring
    header = t['std_msgs/msg/Header'](
        stamp=t['builtin_interfaces/msg/Time'](sec=stamp // 10 ** 9, nanosec=stamp % 10 ** 9),
        frame_id=frame)
    return t['sensor_msgs/msg/PointCloud2'](
        header=header, height=1, width=n, fields=fields, is_bigendian=False,
        point_step=dt.itemsize, row_step=dt.itemsize * n,
        data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)


def _odom_msg(ts, T: np.ndarray, stamp: int, frame: str, child: str):
    from scipy.spatial.transform import Rotation

    t = ts.types
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    pose = t['geometry_msgs/msg/Pose'](
        position=t['geometry_msgs/msg/Point'](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
        orientation=t['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]))
    zero = t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
    header = t['std_msgs/msg/Header'](
        stamp=t['builtin_interfaces/msg/Time'](sec=stamp // 10 ** 9, nanosec=stamp % 10 ** 9),
        frame_id=frame)
    return t['nav_msgs/msg/Odometry'](
        header=header, child_frame_id=child,
        pose=t['geometry_msgs/msg/PoseWithCovariance'](pose=pose, covariance=np.zeros(36)),
        twist=t['geometry_msgs/msg/TwistWithCovariance'](
            twist=t['geometry_msgs/msg/Twist'](linear=zero, angular=zero),
            covariance=np.zeros(36)))


def write_bag(path: Path, sensor: Sensor, clouds, T_gt, stamps, odom, odom_stamps) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    if path.exists():
        shutil.rmtree(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_pts = w.add_connection('/points', 'sensor_msgs/msg/PointCloud2', typestore=ts)
        c_gt = w.add_connection('/ground_truth', 'nav_msgs/msg/Odometry', typestore=ts)
        c_od = w.add_connection('/odom', 'nav_msgs/msg/Odometry', typestore=ts) \
            if odom is not None else None
        events = [(int(s), 1, i) for i, s in enumerate(stamps)]
        if odom is not None:
            events += [(int(s), 0, i) for i, s in enumerate(odom_stamps)]
        for stamp, kind, i in sorted(events):
            if kind == 0:
                w.write(c_od, stamp, ts.serialize_cdr(
                    _odom_msg(ts, odom[i], stamp, 'odom', 'base_link'), 'nav_msgs/msg/Odometry'))
                continue
            pts, ring = clouds[i]
            w.write(c_pts, stamp, ts.serialize_cdr(_cloud_msg(ts, pts, ring, stamp, sensor.layout),
                                                   'sensor_msgs/msg/PointCloud2'))
            w.write(c_gt, stamp, ts.serialize_cdr(
                _odom_msg(ts, T_gt[i], stamp, 'map', 'base_link'), 'nav_msgs/msg/Odometry'))


# ---------------------------------------------------------------- the protocol
def run(cmd: list[str], log: Path) -> None:
    with open(log, 'a') as f:
        f.write('$ ' + ' '.join(cmd) + '\n')
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=REPO).returncode
    if rc:
        raise SystemExit(f'{cmd[3]} failed (rc {rc}); see {log}')


def summarise(name: str, sc: Scenario, js: dict) -> dict:
    res = js['results']
    m = res['msgv']
    row = {'scenario': name, 'queries': m['num_queries'],
           'localised': 100 * m['published']['localised'],
           'wrong': 100 * m['published']['wrong'],
           'r1_none': 100 * res['none']['recall_at_1']['3'],
           'r1_msgv': 100 * m['recall_at_1']['3'],
           'r5_msgv': 100 * m['recall_at_5']['3'], 'sr_all': 100 * m['success_rate_all'],
           'ms': m['runtime_ms']['total']['mean'],
           'map_sensor': sc.map_sensor, 'query_sensor': sc.query_sensor}
    sc_peer = res.get('peers', {}).get('scan_context')
    if sc_peer:
        row['r1_scan_context'] = 100 * sc_peer['recall_at_1']['3']
        row['sr_scan_context'] = 100 * sc_peer['success_rate_all']
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--out', type=Path, default=REPO / 'bench_out' / 'foreign')
    ap.add_argument('--only', default='')
    ap.add_argument('--set', default='default', choices=sorted(SCENARIO_SETS),
                    help='scenario set: the default six, solid_state (Livox-style sensors), '
                         'snow (leaf-off queries over snow), handheld (roll / pitch swing), '
                         'steep (8-14 m relief), offset (revisits 6-10 m off the mapped '
                         'line) or all')
    ap.add_argument('--submaps', type=int, default=SUBMAPS,
                    help="per session (default: 36, or the scenario's own)")
    ap.add_argument('--spacing', type=float, default=4.0, help='m between submaps')
    ap.add_argument('--no-peers', action='store_true')
    ap.add_argument('--fresh', action='store_true')
    ap.add_argument('--reuse', action='store_true',
                    help='only summarise the result.json files already in --out')
    ap.add_argument('--seed-offset', type=int, default=0,
                    help='added to every scenario seed: new worlds from the same recipes '
                         '(use another --out)')
    ap.add_argument('--margin', type=float, default=45.0, help='m of forest beside the path')
    ap.add_argument('--weights', default=None)
    ap.add_argument('--config', default=None, help='YAML config for build-map and evaluate')
    ap.add_argument('--every', type=int, default=1, help='evaluate every N-th query')
    args = ap.parse_args()
    rows = []
    for sc in SCENARIO_SETS[args.set]:
        if args.only and not any(s in sc.name for s in args.only.split(',')):
            continue
        sc = replace(sc, seed=sc.seed + args.seed_offset)     # other worlds, same recipes
        d = args.out / sc.name
        if args.reuse:
            if (d / 'result.json').is_file():
                rows.append(summarise(sc.name, sc, json.loads((d / 'result.json').read_text())))
            continue
        if args.fresh and d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True, exist_ok=True)
        log = d / 'log.txt'
        t0 = time.perf_counter()
        bags = [d / f'session_{s:02d}' for s in (0, 1)]
        if not all((b / 'metadata.yaml').exists() for b in bags):
            n = sc.extra.get('submaps', args.submaps) if args.submaps == SUBMAPS else args.submaps
            world = make_world(sc, n * args.spacing + sc.window_m + 12, args.margin)
            for s, bag in enumerate(bags):
                clouds, T_gt, stamps, odom, odom_stamps = simulate(world, sc, s, n, args.spacing,
                                                                   progress=True)
                sensor = SENSORS[sc.map_sensor if s == 0 else sc.query_sensor]
                write_bag(bag, sensor, clouds, T_gt, stamps, odom, odom_stamps)
                print(f'{sc.name} session {s}: {len(clouds)} submaps, '
                      f'{np.mean([len(c[0]) for c in clouds]):.0f} points each', flush=True)
        t_sim = time.perf_counter() - t0
        common = (['--weights', args.weights] if args.weights else []) + \
            (['--config', args.config] if args.config else [])
        mp, js = d / 'map', d / 'result.json'
        run([*HOTFLOC, 'build-map', str(bags[0]), '-o', str(mp), '--overwrite', '--no-progress',
             *common], log)
        peers = [] if args.no_peers else ['--peers', 'scan_context']
        run([*HOTFLOC, 'evaluate', str(bags[1]), '--map', str(mp), '--reranker', 'all',
             '--json', str(js), '--no-progress', '--every', str(args.every), *peers, *common],
            log)
        row = summarise(sc.name, sc, json.loads(js.read_text()))
        row['seconds'] = {'simulate': round(t_sim, 1), 'total': round(time.perf_counter() - t0, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    (args.out / 'summary.json').write_text(json.dumps(rows, indent=1))
    print('\n| scenario | sensors map / query | queries | localised | wrong | R@1 none | '
          'R@1 msgv | R@5 msgv | SR all | Scan Context R@1 / SR | ms |')
    print('|---|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        peer = f"{r['r1_scan_context']:.1f} / {r['sr_scan_context']:.1f}" \
            if 'r1_scan_context' in r else '-'
        print(f"| {r['scenario']} | {r['map_sensor']} / {r['query_sensor']} | {r['queries']} | "
              f"{r['localised']:.1f} | {r['wrong']:.1f} | {r['r1_none']:.1f} | "
              f"{r['r1_msgv']:.1f} | {r['r5_msgv']:.1f} | {r['sr_all']:.1f} | {peer} | "
              f"{r['ms']:.0f} |")
    print(f'\n{load_and_probe_text()}')


if __name__ == '__main__':
    main()
