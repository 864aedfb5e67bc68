"""Simulator presets: world, sensor, trajectory and session-change parameters.

Every length is metres, every angle degrees unless the name says otherwise. ``get_preset(name,
seed)`` returns a fresh ``SimPreset``; the ``mixed`` family draws a different forest from the
seed (preset parameters randomised per seed) for training variety; the ``varied`` family is the
``mixed`` world of the same seed whose later sessions may carry another LiDAR (model, mount,
noise) and accumulate over another window, as a robot revisiting with other hardware does.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from hotfloc_core.errors import ConfigError


@dataclass
class SensorSpec:
    """Spinning multi-beam LiDAR (sensor frame: x forward, z up)."""

    name: str = 'os1_32'
    beams: int = 32
    vfov_deg: tuple[float, float] = (-22.5, 22.5)
    azimuth_steps: int = 1024
    max_range_m: float = 80.0
    min_range_m: float = 0.8
    range_noise_m: float = 0.02
    dropout: float = 0.1
    mount_height_m: float = 1.8
    mount_tilt_deg: float = 0.0
    mount_spin: bool = False                   # tilted sensor on a motor (Wild-Places style)
    beam_gamma: float = 1.0                    # > 1 packs beams towards the FOV centre


SENSORS: dict[str, SensorSpec] = {
    'vlp16': SensorSpec('vlp16', 16, (-15.0, 15.0), 1024, 100.0, 0.8, 0.03, 0.08),
    'hdl32': SensorSpec('hdl32', 32, (-30.67, 10.67), 1024, 80.0, 0.8, 0.02, 0.1),
    'os1_32': SensorSpec('os1_32', 32, (-22.5, 22.5), 1024, 80.0, 0.8, 0.02, 0.1),
    'os1_64': SensorSpec('os1_64', 64, (-22.5, 22.5), 1024, 90.0, 0.8, 0.02, 0.12),
    'os0_128': SensorSpec('os0_128', 128, (-45.0, 45.0), 512, 50.0, 0.5, 0.015, 0.15),
    'vls128': SensorSpec('vls128', 128, (-25.0, 15.0), 900, 120.0, 0.8, 0.02, 0.15,
                         beam_gamma=1.8),
}


@dataclass
class SpeciesMix:
    """Relative weights of the tree models (see ``trees.py``)."""

    eucalypt: float = 0.0
    pine: float = 0.0
    broadleaf: float = 0.0
    conifer: float = 0.0
    snag: float = 0.0
    mtree: float = 0.0

    def normalised(self) -> tuple[list[str], np.ndarray]:
        names = [f.name for f in dataclasses.fields(self)]
        w = np.array([getattr(self, n) for n in names], dtype=np.float64)
        if w.sum() <= 0:
            raise ConfigError('sim.species: all weights are zero')
        return names, w / w.sum()


@dataclass
class WorldSpec:
    """What stands in the world and how the ground looks."""

    kind: str = 'forest'                       # forest | urban
    tree_density_per_ha: float = 400.0
    layout: str = 'random'                     # random | rows | clustered
    row_spacing_m: float = 4.0
    tree_spacing_m: float = 3.0
    row_jitter_m: float = 0.3
    species: SpeciesMix = field(default_factory=lambda: SpeciesMix(eucalypt=1.0))
    height_m: tuple[float, float] = (12.0, 30.0)
    trunk_radius_m: tuple[float, float] = (0.1, 0.45)
    lean_std_deg: float = 5.0
    crown_density: float = 1.0                 # leaf-card count multiplier
    leaf_scale: float = 1.0                    # leaf-card size multiplier
    undergrowth_per_ha: float = 800.0
    shrub_height_m: tuple[float, float] = (0.4, 2.0)
    grass_per_m2: float = 0.25                 # low ground-cover cards (tussocks, litter)
    logs_per_ha: float = 30.0
    rocks_per_ha: float = 20.0
    terrain_amplitude_m: float = 3.0
    terrain_wavelength_m: float = 80.0
    terrain_slope: float = 0.03
    terrain_roughness_m: float = 0.04
    terrain_res_m: float = 0.7
    rut_depth_m: float = 0.12
    corridor_clearance_m: float = 2.2          # no trunk closer to the track centreline
    margin_m: float = 45.0                     # objects kept within this distance of a track
    buildings_per_km: float = 0.0              # urban
    poles_per_km: float = 0.0
    cars_per_km: float = 0.0
    street_trees_per_km: float = 0.0
    block_m: float = 80.0                      # urban street-grid block size


@dataclass
class ChangeSpec:
    """How the world changes between sessions (applied per session after the first)."""

    p_fall: float = 0.03
    p_cut: float = 0.02
    saplings_per_ha: float = 40.0
    crown_growth: float = 0.08                 # relative crown-size change std
    p_shed: float = 0.15                       # probability a tree sheds foliage
    shed_keep: float = 0.5                     # foliage kept when shedding
    p_car_moved: float = 0.7
    deciduous_fraction: float = 0.0            # of broadleaf / mtree trees: leaf-off in winter


@dataclass
class TrajectorySpec:
    """Track shape, sampling and odometry drift."""

    submap_spacing_m: float = 3.0
    window_m: float = 12.0                     # distance of travel accumulated per submap
    scan_spacing_m: float = 1.0                # one simulated sweep per this much travel
    crop_radius_m: float = 30.0
    voxel_m: float = 0.4
    speed_mps: float = 1.5
    odom_rate_hz: float = 10.0
    turn_sigma: float = 0.05                   # curvature random walk, 1/m per sqrt(m)
    area_radius_m: float = 90.0                # soft bound of the track around the origin
    lateral_offset_m: tuple[float, float] = (0.5, 2.0)
    overlap: float = 0.8                       # fraction of a query's travel over the database
    wobble_deg: float = 2.0                    # handheld / vehicle roll-pitch wobble
    drift_scale_std: float = 0.01
    drift_yaw_deg_per_100m: float = 1.0
    drift_z_per_100m: float = 0.2
    scan_jitter_m: float = 0.02                # per-sweep pose error within a submap (std)
    scan_jitter_deg: float = 0.1


@dataclass
class AerialSpec:
    """Nadir ALS tiles."""

    tile_m: float = 70.0
    tile_spacing_m: float = 50.0
    pulses_per_m2: float = 6.0
    max_returns: int = 3
    max_scan_angle_deg: float = 20.0
    altitude_m: float = 400.0
    range_noise_m: float = 0.05
    voxel_m: float = 0.4


@dataclass
class SimPreset:
    name: str = 'eucalypt_dense'
    world: WorldSpec = field(default_factory=WorldSpec)
    changes: ChangeSpec = field(default_factory=ChangeSpec)
    sensor: SensorSpec = field(default_factory=lambda: dataclasses.replace(SENSORS['os1_32']))
    trajectory: TrajectorySpec = field(default_factory=TrajectorySpec)
    aerial: AerialSpec = field(default_factory=AerialSpec)
    num_submaps: int = 150                     # per session (default)
    # per-session sensor / trajectory (index = session); sessions beyond a list use the above
    session_sensors: list[SensorSpec] = field(default_factory=list)
    session_trajectories: list[TrajectorySpec] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def sensor_for(self, session: int) -> SensorSpec:
        """The LiDAR of ``session``."""
        return self.session_sensors[session] if session < len(self.session_sensors) \
            else self.sensor

    def trajectory_for(self, session: int) -> TrajectorySpec:
        """The trajectory settings of ``session``."""
        return self.session_trajectories[session] \
            if session < len(self.session_trajectories) else self.trajectory


def _eucalypt_dense() -> SimPreset:
    return SimPreset(
        'eucalypt_dense',
        world=WorldSpec(tree_density_per_ha=650.0,
                        species=SpeciesMix(eucalypt=0.8, snag=0.08, broadleaf=0.12),
                        height_m=(10.0, 34.0), trunk_radius_m=(0.08, 0.5), lean_std_deg=7.0,
                        undergrowth_per_ha=1800.0, logs_per_ha=60.0, rocks_per_ha=15.0),
        sensor=dataclasses.replace(SENSORS['vlp16'], mount_tilt_deg=45.0, mount_spin=True,
                                   mount_height_m=1.5))


def _pine_plantation() -> SimPreset:
    return SimPreset(
        'pine_plantation',
        world=WorldSpec(layout='rows', row_spacing_m=4.0, tree_spacing_m=2.8, row_jitter_m=0.2,
                        species=SpeciesMix(pine=0.96, snag=0.04), height_m=(18.0, 26.0),
                        trunk_radius_m=(0.14, 0.26), lean_std_deg=1.5, undergrowth_per_ha=300.0,
                        logs_per_ha=20.0, rocks_per_ha=2.0, terrain_amplitude_m=1.5,
                        terrain_slope=0.02, corridor_clearance_m=2.0),
        changes=ChangeSpec(p_fall=0.01, p_cut=0.04, saplings_per_ha=10.0, p_shed=0.05),
        sensor=dataclasses.replace(SENSORS['os1_64']),
        trajectory=TrajectorySpec(scan_spacing_m=1.5))


def _open_woodland() -> SimPreset:
    return SimPreset(
        'open_woodland',
        world=WorldSpec(tree_density_per_ha=140.0, layout='clustered',
                        species=SpeciesMix(eucalypt=0.4, broadleaf=0.4, mtree=0.15, snag=0.05),
                        height_m=(6.0, 22.0), trunk_radius_m=(0.12, 0.6), lean_std_deg=8.0,
                        undergrowth_per_ha=400.0, logs_per_ha=15.0, rocks_per_ha=40.0,
                        terrain_amplitude_m=5.0, terrain_wavelength_m=120.0),
        changes=ChangeSpec(deciduous_fraction=0.6),
        sensor=dataclasses.replace(SENSORS['hdl32']))


def _urban() -> SimPreset:
    return SimPreset(
        'urban',
        world=WorldSpec(kind='urban', tree_density_per_ha=0.0,
                        species=SpeciesMix(broadleaf=1.0), height_m=(6.0, 14.0),
                        undergrowth_per_ha=0.0, logs_per_ha=0.0, rocks_per_ha=0.0,
                        terrain_amplitude_m=0.6, terrain_wavelength_m=200.0, terrain_slope=0.01,
                        terrain_roughness_m=0.01, terrain_res_m=1.0, rut_depth_m=0.0,
                        grass_per_m2=0.0,
                        corridor_clearance_m=7.0, buildings_per_km=45.0, poles_per_km=40.0,
                        cars_per_km=90.0, street_trees_per_km=30.0),
        changes=ChangeSpec(p_fall=0.0, p_cut=0.01, saplings_per_ha=0.0, p_car_moved=0.8,
                           deciduous_fraction=0.8),
        sensor=dataclasses.replace(SENSORS['os1_64'], mount_height_m=2.0),
        trajectory=TrajectorySpec(speed_mps=6.0, lateral_offset_m=(1.5, 3.5),
                                  scan_spacing_m=1.5, submap_spacing_m=4.0, window_m=16.0,
                                  wobble_deg=0.5))


def _tiny() -> SimPreset:
    return SimPreset(
        'tiny',
        world=WorldSpec(tree_density_per_ha=300.0,
                        species=SpeciesMix(eucalypt=0.5, pine=0.2, broadleaf=0.2, snag=0.1),
                        height_m=(8.0, 18.0), undergrowth_per_ha=300.0, margin_m=30.0,
                        terrain_res_m=1.0),
        sensor=SensorSpec('tiny16', 16, (-15.0, 15.0), 360, 40.0, 0.5, 0.02, 0.05),
        trajectory=TrajectorySpec(submap_spacing_m=4.0, window_m=8.0, scan_spacing_m=2.0,
                                  crop_radius_m=25.0, area_radius_m=30.0, overlap=0.75),
        aerial=AerialSpec(tile_m=60.0, tile_spacing_m=45.0, pulses_per_m2=2.0),
        num_submaps=8)


PRESETS = {
    'eucalypt_dense': _eucalypt_dense,
    'pine_plantation': _pine_plantation,
    'open_woodland': _open_woodland,
    'urban': _urban,
    'tiny': _tiny,
}
PRESET_NAMES = tuple(PRESETS) + ('mixed', 'varied')
# share of ``varied`` worlds whose later sessions change the LiDAR / accumulation window
VARIED_SENSOR_PROB = 0.6
VARIED_WINDOW_PROB = 0.4


def get_preset(name: str, seed: int = 0) -> SimPreset:
    """A fresh preset by name; ``mixed`` (or ``mixed_<n>``) randomises a forest from ``seed``."""
    if name == 'varied' or name.startswith('varied_'):
        return varied_preset(seed)
    if name == 'mixed' or name.startswith('mixed_'):
        return mixed_preset(seed)
    if name not in PRESETS:
        raise ConfigError(f"sim.preset: unknown preset '{name}'; choose one of "
                          f"{', '.join(PRESET_NAMES)}")
    return PRESETS[name]()


def mixed_preset(seed: int) -> SimPreset:
    """A forest preset whose structure, sensor and change rates are drawn from ``seed``."""
    rng = np.random.default_rng([seed, 7177])
    base = str(rng.choice(['eucalypt_dense', 'pine_plantation', 'open_woodland']))
    p = PRESETS[base]()
    w = p.world
    w.tree_density_per_ha *= float(np.exp(rng.normal(0.0, 0.45)))
    w.layout = str(rng.choice(['random', 'rows', 'clustered'], p=[0.5, 0.25, 0.25]))
    w.row_spacing_m = float(rng.uniform(3.0, 6.0))
    w.tree_spacing_m = float(rng.uniform(2.2, 4.5))
    w.species = SpeciesMix(*rng.dirichlet(np.full(6, 0.6)).tolist())
    lo = float(rng.uniform(5.0, 15.0))
    w.height_m = (lo, lo + float(rng.uniform(5.0, 25.0)))
    w.trunk_radius_m = (float(rng.uniform(0.06, 0.15)), float(rng.uniform(0.2, 0.6)))
    w.lean_std_deg = float(rng.uniform(1.0, 10.0))
    w.crown_density = float(rng.uniform(0.5, 1.6))
    w.leaf_scale = float(rng.uniform(0.6, 1.6))
    w.undergrowth_per_ha = float(rng.uniform(0.0, 2500.0))
    w.grass_per_m2 = float(rng.uniform(0.0, 0.8))
    w.logs_per_ha = float(rng.uniform(0.0, 80.0))
    w.rocks_per_ha = float(rng.uniform(0.0, 60.0))
    w.terrain_amplitude_m = float(rng.uniform(0.3, 8.0))
    w.terrain_wavelength_m = float(rng.uniform(40.0, 160.0))
    w.terrain_slope = float(rng.uniform(0.0, 0.08))
    c = p.changes
    c.p_fall = float(rng.uniform(0.0, 0.08))
    c.p_cut = float(rng.uniform(0.0, 0.06))
    c.saplings_per_ha = float(rng.uniform(0.0, 80.0))
    c.crown_growth = float(rng.uniform(0.0, 0.2))
    c.p_shed = float(rng.uniform(0.0, 0.4))
    c.deciduous_fraction = float(rng.choice([0.0, rng.uniform(0.0, 1.0)]))
    w.terrain_roughness_m = float(rng.uniform(0.01, 0.08))
    p.sensor = _random_sensor(rng)
    t = p.trajectory
    t.turn_sigma = float(rng.uniform(0.02, 0.09))
    t.lateral_offset_m = (float(rng.uniform(0.0, 1.0)), float(rng.uniform(1.0, 3.0)))
    t.wobble_deg = float(rng.uniform(0.3, 4.0))
    t.window_m = float(rng.uniform(8.0, 20.0))
    t.scan_jitter_m = float(rng.uniform(0.0, 0.05))
    t.scan_jitter_deg = float(rng.uniform(0.0, 0.3))
    t.scan_spacing_m = _scan_spacing_m(p.sensor)
    t.drift_scale_std = float(rng.uniform(0.0, 0.02))
    t.drift_yaw_deg_per_100m = float(rng.uniform(0.0, 3.0))
    p.name = f'mixed_{seed}'
    return p


def varied_preset(seed: int, sessions: int = 4) -> SimPreset:
    """``mixed_preset(seed)`` (same world, same first session) whose sessions after the first
    each carry, with ``VARIED_SENSOR_PROB``, another randomly drawn LiDAR and, with
    ``VARIED_WINDOW_PROB``, another accumulation window (draws from their own stream)."""
    p = mixed_preset(seed)
    rng = np.random.default_rng([seed, 7178])
    p.session_sensors, p.session_trajectories = [p.sensor], [p.trajectory]
    for _ in range(1, sessions):
        sensor = _random_sensor(rng) if rng.uniform() < VARIED_SENSOR_PROB else p.sensor
        t = dataclasses.replace(p.trajectory, scan_spacing_m=_scan_spacing_m(sensor))
        if rng.uniform() < VARIED_WINDOW_PROB:     # never longer: the track fits the first
            t.window_m = float(rng.uniform(min(4.0, t.window_m), t.window_m))
        p.session_sensors.append(sensor)
        p.session_trajectories.append(t)
    p.name = f'varied_{seed}'
    return p


def _random_sensor(rng: np.random.Generator) -> SensorSpec:
    """A LiDAR model of ``SENSORS`` with a random mount, noise, dropout and beam packing."""
    sensor = SENSORS[str(rng.choice(sorted(SENSORS)))]
    return dataclasses.replace(
        sensor, mount_height_m=float(rng.uniform(1.2, 2.4)),
        mount_tilt_deg=float(rng.choice([0.0, 0.0, rng.uniform(-20.0, 20.0), 45.0])),
        mount_spin=bool(rng.uniform() < 0.25),
        range_noise_m=float(rng.uniform(0.005, 0.04)), dropout=float(rng.uniform(0.0, 0.3)),
        beam_gamma=float(rng.choice([sensor.beam_gamma, rng.uniform(1.0, 2.0)])))


def _scan_spacing_m(sensor: SensorSpec) -> float:
    """Travel between sweeps: dense sensors sweep less often (bounded ray budget per metre)."""
    return float(np.clip(sensor.beams * sensor.azimuth_steps / 40000.0, 1.0, 2.5))
