"""Tiny seeded folder datasets for the training tests (trunks + ground, two sessions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hotfloc_core.geometry import apply, invert, make_transform, matrix_to_quat, rotation_z


def world_points(rng: np.random.Generator, extent_m: float = 60.0, trees: int = 40,
                 points_per_tree: int = 120) -> np.ndarray:
    """(N, 3) float64 map-frame points: a noisy ground plane and vertical trunks."""
    ground = np.c_[rng.uniform(-extent_m / 2, extent_m / 2, (3000, 2)), rng.normal(0, 0.05, 3000)]
    centres = rng.uniform(-extent_m / 2, extent_m / 2, (trees, 2))
    radius = rng.uniform(0.2, 0.6, trees)
    parts = [ground]
    for c, r in zip(centres, radius):
        a = rng.uniform(0, 2 * np.pi, points_per_tree)
        z = rng.uniform(0, rng.uniform(4, 12), points_per_tree)
        parts.append(np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a), z])
    return np.concatenate(parts)


def write_session(root: Path, world: np.ndarray, poses: list[np.ndarray],
                  rng: np.random.Generator, radius_m: float = 15.0) -> Path:
    """Folder dataset of body-frame crops of ``world`` at ``poses`` (T_map_body)."""
    (root / 'submaps').mkdir(parents=True, exist_ok=True)
    lines = ['file,stamp_ns,x,y,z,qx,qy,qz,qw']
    for i, T in enumerate(poses):
        near = world[np.linalg.norm(world[:, :2] - T[:2, 3], axis=1) < radius_m]
        body = apply(invert(T), near) + rng.normal(0, 0.02, near.shape)
        name = f'{i:06d}.npy'
        np.save(root / 'submaps' / name, body.astype(np.float32))
        q = matrix_to_quat(T[:3, :3])
        lines.append(f'{name},{i * 10**8},{T[0, 3]},{T[1, 3]},{T[2, 3]},'
                     f'{q[0]},{q[1]},{q[2]},{q[3]}')
    (root / 'poses.csv').write_text('\n'.join(lines) + '\n')
    return root


def make_run(out: Path, seed: int, n_per_session: int = 8, spacing_m: float = 2.5) -> Path:
    """A simulator-like run ``out/folders/session_0{0,1}``: the same path driven twice, the
    second time with a 1 m lateral offset and different headings."""
    rng = np.random.default_rng(seed)
    world = world_points(rng)
    for s in range(2):
        poses = [make_transform(rotation_z(rng.uniform(-np.pi, np.pi)),
                                np.array([-10 + i * spacing_m, float(s), 0.0]))
                 for i in range(n_per_session)]
        write_session(out / 'folders' / f'session_{s:02d}', world, poses, rng)
    return out


def train_stopped_then_resumed(tmp_path: Path, config: dict) -> tuple[Path, Path]:
    """Write ``config`` as YAML; `hotfloc train` with --max-minutes 0 must export nothing,
    then --resume --export must finish; returns (config path, exported weights path)."""
    import yaml

    from hotfloc_ros.cli import main as cli_main

    path = tmp_path / 'cfg.yaml'
    path.write_text(yaml.safe_dump(config))
    weights = tmp_path / 'w.safetensors'
    assert cli_main(['train', str(path), '--max-minutes', '0', '--export', str(weights)]) == 0
    assert not weights.exists()
    assert cli_main(['train', str(path), '--resume', '--export', str(weights)]) == 0
    return path, weights
