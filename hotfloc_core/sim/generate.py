"""Top-level simulator API: one world, several sessions, aerial tiles, all writers.

``generate(out_dir, preset, seed, ...)`` writes the fixed output layout (docs/architecture.md,
"Data on disk"); ``simulate(preset, seed, ...)`` returns the same data in memory (for training
loops that do not want disk). Deterministic for a given preset name, seed and sizes.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hotfloc_core.errors import ConfigError
from hotfloc_core.sim.aerial import AerialData, simulate_aerial
from hotfloc_core.sim.paths import forest_track, session_length_m, street_network, track_length_m
from hotfloc_core.sim.presets import SimPreset, get_preset
from hotfloc_core.sim.session import EPOCH_NS, SessionData, session_scene, simulate_session
from hotfloc_core.sim.terrain import Terrain
from hotfloc_core.sim.world import World, build_world, session_season

log = logging.getLogger(__name__)


@dataclass
class SimResult:
    preset: SimPreset
    seed: int
    world: World
    sessions: list[SessionData]
    aerial: AerialData | None
    timings_s: dict[str, float] = field(default_factory=dict)
    out_dir: Path | None = None


def make_world(preset: SimPreset, seed: int, num_submaps: int, num_sessions: int) -> World:
    """Tracks, terrain and object layout of a world (deterministic in ``seed``)."""
    spec = preset.trajectory
    rng = np.random.default_rng([seed, 0])
    length = track_length_m(spec, num_submaps, num_sessions)
    if preset.world.kind == 'urban':
        track, cross = street_network(rng, preset.world.block_m, length)
        tracks = [track] + cross
    else:
        tracks = [forest_track(rng, spec, length, session_length_m(spec, num_submaps))]
    terrain = Terrain(preset.world, tracks, np.random.default_rng([seed, 2]))
    return build_world(preset, seed, tracks, terrain)


def simulate(preset: str | SimPreset = 'tiny', seed: int = 0, num_sessions: int = 2,
             num_submaps: int | None = None, aerial: bool = True, progress: bool = False
             ) -> SimResult:
    """Simulate a world in memory: ``num_sessions`` sessions of ``num_submaps`` submaps each."""
    p = get_preset(preset, seed) if isinstance(preset, str) else preset
    n = int(num_submaps if num_submaps is not None else p.num_submaps)
    if n < 1 or num_sessions < 1:
        raise ConfigError('sim: num_submaps and num_sessions must be >= 1')
    timings = {}
    t0 = time.perf_counter()
    world = make_world(p, seed, n, num_sessions)
    timings['world'] = time.perf_counter() - t0
    sessions = []
    air = None
    for k in range(num_sessions):
        t1 = time.perf_counter()
        log.info('%s seed %d: meshing session %02d (%d trees)', p.name, seed, k, len(world.trees))
        scene = session_scene(world, k)
        timings[f'mesh_{k:02d}'] = time.perf_counter() - t1
        sessions.append(simulate_session(world, k, n, progress=progress, scene=scene))
        timings[sessions[-1].name] = sessions[-1].seconds
        if k == 0 and aerial:
            # ALS of the database-session world (flown a month before it), same scene.
            t1 = time.perf_counter()
            air = simulate_aerial(world, 0, EPOCH_NS - 30 * 86_400 * 10 ** 9, scene=scene[0],
                                  progress=progress)
            timings['aerial'] = time.perf_counter() - t1
        del scene
    timings['total'] = time.perf_counter() - t0
    return SimResult(p, seed, world, sessions, air, timings)


def generate(out_dir: str | Path, preset: str | SimPreset = 'tiny', seed: int = 0,
             num_sessions: int = 2, num_submaps: int | None = None, storage: str = 'mcap',
             write_bags: bool = True, aerial: bool = True, summary: bool = True,
             progress: bool = False) -> SimResult:
    """Simulate and write ``out_dir`` (world.json, bags/, folders/, aerial/, splits.json,
    summary.md + PNGs). Returns the in-memory result too."""
    from hotfloc_core.sim.writers import write_bag, write_folder, write_splits

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res = simulate(preset, seed, num_sessions, num_submaps, aerial, progress)
    t0 = time.perf_counter()
    for s in res.sessions:
        write_folder(out / 'folders' / s.name, s.submaps, s.T_map_body, s.stamps_ns)
        if write_bags:
            write_bag(out / 'bags' / s.name, s, storage)
    if res.aerial is not None:
        stamps = np.full(len(res.aerial.tiles), res.aerial.stamp_ns, np.int64)
        write_folder(out / 'aerial', res.aerial.tiles, res.aerial.T_map_tile, stamps)
    write_splits(out / 'splits.json', res.sessions, res.aerial,
                 positive_radius_m=3.0, cross_radius_m=30.0)
    res.timings_s['write'] = time.perf_counter() - t0
    (out / 'world.json').write_text(json.dumps(world_summary(res), indent=1))
    if summary:
        from hotfloc_core.sim.summary import write_summary
        t1 = time.perf_counter()
        write_summary(out, res)
        res.timings_s['summary'] = time.perf_counter() - t1
        (out / 'world.json').write_text(json.dumps(world_summary(res), indent=1))
    res.out_dir = out
    return res


def world_summary(res: SimResult) -> dict:
    """JSON-able description of a run (parameters, counts, timings, track)."""
    w = res.world
    species: dict[str, int] = {}
    for t in w.trees:
        species[t.species] = species.get(t.species, 0) + 1
    track = w.tracks[0].points[::10]
    return {
        'schema': 'hotfloc-sim-world/1',
        'preset': res.preset.name,
        'seed': res.seed,
        'parameters': res.preset.to_dict(),
        'bounds_m': [float(v) for v in w.bounds],
        'counts': {'trees': len(w.trees), 'species': species, 'logs': len(w.logs),
                   'rocks': len(w.rocks), 'buildings': len(w.buildings),
                   'poles': len(w.poles), 'car_slots': len(w.car_slots),
                   'aerial_tiles': len(res.aerial.tiles) if res.aerial else 0},
        'sessions': [{'name': s.name, 'num_submaps': len(s.submaps),
                      'triangles': s.num_triangles,
                      'mean_points': float(np.mean([len(p) for p in s.submaps])),
                      'start_ns': int(s.stamps_ns[0]), 'end_ns': int(s.stamps_ns[-1]),
                      'direction': 'reverse' if s.index % 2 else 'forward',
                      'season': session_season(w, s.index)}
                     for s in res.sessions],
        'track_xy_m': np.round(track, 2).tolist(),
        'timings_s': {k: round(v, 3) for k, v in res.timings_s.items()},
        'frames': {'map': 'world, z up', 'base_link': 'platform at the submap window centre',
                   'odom': 'drifting odometry origin (session start)'},
    }
