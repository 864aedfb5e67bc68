"""Markdown + PNG summary of a simulator run: top view of the world and trajectories, a few
submaps (top and side views), an aerial tile, counts and timings."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hotfloc_core.geometry import apply
from hotfloc_core.sim.world import session_season


def _figure():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def _thin(points: np.ndarray, n: int = 12000) -> np.ndarray:
    """At most n points, evenly strided (keeps PNGs small)."""
    return points[::max(1, len(points) // n)]


def plot_world(path: Path, res) -> None:
    """Top view: trees (size ~ height), buildings, cars, trajectories, aerial tiles."""
    plt = _figure()
    w = res.world
    fig, ax = plt.subplots(figsize=(9, 9))
    b = w.bounds
    gx, gy = np.meshgrid(np.linspace(b[0], b[2], 200), np.linspace(b[1], b[3], 200))
    z = w.terrain.smooth_height(np.column_stack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
    ax.contourf(gx, gy, z, levels=20, cmap='Greys', alpha=0.35)
    colours = {'eucalypt': 'tab:green', 'pine': 'darkgreen', 'conifer': 'olive',
               'broadleaf': 'limegreen', 'snag': 'saddlebrown', 'mtree': 'seagreen'}
    for sp, col in colours.items():
        t = [tr for tr in w.trees if tr.species == sp]
        if t:
            ax.scatter([q.x for q in t], [q.y for q in t], s=[q.height * 0.6 for q in t],
                       c=col, alpha=0.6, label=f'{sp} ({len(t)})', linewidths=0)
    for row in w.buildings:
        c, s = np.cos(row[5]), np.sin(row[5])
        corners = np.array([[-.5, -.5], [.5, -.5], [.5, .5], [-.5, .5], [-.5, -.5]]) * row[2:4]
        xy = corners @ np.array([[c, s], [-s, c]]) + row[:2]
        ax.fill(xy[:, 0], xy[:, 1], color='tab:orange', alpha=0.6)
    if len(w.car_slots):
        ax.scatter(w.car_slots[:, 0], w.car_slots[:, 1], s=3, c='tab:red', label='car slots')
    for k, tr in enumerate(w.tracks):
        ax.plot(tr.points[:, 0], tr.points[:, 1], color='0.5', lw=0.6, ls=':',
                label='tracks' if k == 0 else None)
    cols = ['tab:blue', 'tab:purple', 'tab:cyan', 'tab:pink']
    for k, s in enumerate(res.sessions):
        xy = s.trajectory.T_map_body[:, :2, 3]
        ax.plot(xy[:, 0], xy[:, 1], color=cols[k % 4], lw=1.5, label=s.name)
        c = s.T_map_body[:, :2, 3]
        ax.scatter(c[:, 0], c[:, 1], s=8, color=cols[k % 4], marker='o')
        ax.annotate('start', xy[0], color=cols[k % 4])
    if res.aerial is not None:
        h = res.preset.aerial.tile_m / 2
        for T in res.aerial.T_map_tile:
            x, y = T[0, 3], T[1, 3]
            ax.plot([x - h, x + h, x + h, x - h, x - h], [y - h, y - h, y + h, y + h, y - h],
                    color='k', lw=0.5, ls='--')
    ax.set_aspect('equal')
    ax.set_xlabel('map x [m]')
    ax.set_ylabel('map y [m]')
    ax.set_title(f'{res.preset.name} seed {res.seed}: world, trajectories, aerial tiles')
    ax.legend(loc='upper right', fontsize=7, markerscale=1.5)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def plot_submaps(path: Path, res, count: int = 3) -> None:
    """Top and side views of a few submaps (body frame, coloured by height)."""
    plt = _figure()
    s0 = res.sessions[0]
    idx = np.linspace(0, len(s0.submaps) - 1, min(count, len(s0.submaps))).astype(int)
    fig, axes = plt.subplots(2, len(idx), figsize=(5 * len(idx), 8), squeeze=False)
    for col, i in enumerate(idx):
        p = _thin(s0.submaps[i])
        o = np.argsort(p[:, 2])
        ax = axes[0, col]
        ax.scatter(p[o, 0], p[o, 1], c=p[o, 2], s=0.3, cmap='viridis')
        ax.set_aspect('equal')
        ax.set_title(f'{s0.name} submap {i}: {len(s0.submaps[i])} pts (top)')
        ax = axes[1, col]
        band = np.abs(p[:, 1]) < 4.0
        ax.scatter(p[band, 0], p[band, 2], c=p[band, 2], s=0.5, cmap='viridis')
        ax.set_aspect('equal')
        ax.set_title('side view, |y| < 4 m')
        ax.set_xlabel('x [m]')
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def plot_aerial(path: Path, res) -> None:
    """One aerial tile with the overlapping ground submap, both in the map frame."""
    plt = _figure()
    a = res.aerial
    s0 = res.sessions[0]
    centres = a.T_map_tile[:, :2, 3]
    j = len(s0.submaps) // 2
    T = s0.T_map_body[j]
    k = int(np.argmin(np.linalg.norm(centres - T[:2, 3], axis=1)))
    tile = apply(a.T_map_tile[k], a.tiles[k])
    ground = apply(T, s0.submaps[j])
    band = np.abs(tile[:, 1] - T[1, 3]) < 3
    gband = np.abs(ground[:, 1] - T[1, 3]) < 3
    tile_side, ground_side = tile[band], ground[gband]
    tile, ground = _thin(tile, 20000), _thin(ground, 8000)
    fig, axes = plt.subplots(1, 2, figsize=(14, 6.5))
    axes[0].scatter(tile[:, 0], tile[:, 1], c=tile[:, 2], s=0.3, cmap='terrain')
    axes[0].scatter(ground[:, 0], ground[:, 1], s=0.1, c='r', alpha=0.3)
    axes[0].set_aspect('equal')
    axes[0].set_title(f'aerial tile {k} (terrain colours) + ground submap {j} (red), map frame')
    axes[1].scatter(tile_side[:, 0], tile_side[:, 2], s=0.5, c='tab:green', label='aerial')
    axes[1].scatter(ground_side[:, 0], ground_side[:, 2], s=0.5, c='r', label='ground')
    axes[1].set_aspect('equal')
    axes[1].legend()
    axes[1].set_title('side view, 6 m slice through the submap centre')
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def write_summary(out: Path, res) -> None:
    out = Path(out)
    plot_world(out / 'world.png', res)
    plot_submaps(out / 'submaps.png', res)
    if res.aerial is not None and len(res.aerial.tiles):
        plot_aerial(out / 'aerial.png', res)
    w = res.world
    lines = [f'# Simulator run: preset `{res.preset.name}`, seed {res.seed}', '',
             f'- world bounds (m): {np.round(w.bounds, 1).tolist()}',
             f'- trees {len(w.trees)}, logs {len(w.logs)}, rocks {len(w.rocks)}, '
             f'buildings {len(w.buildings)}, poles {len(w.poles)}, car slots {len(w.car_slots)}',
             f'- sensor: {res.preset.sensor.name} ({res.preset.sensor.beams} beams, '
             f'{res.preset.sensor.vfov_deg} deg, {res.preset.sensor.max_range_m} m, '
             f'tilt {res.preset.sensor.mount_tilt_deg:.0f} deg'
             f"{', spinning mount' if res.preset.sensor.mount_spin else ''})",
             f'- aerial tiles: {len(res.aerial.tiles) if res.aerial else 0}', '',
             '| session | season | submaps | mean points | triangles | seconds |',
             '|---|---|---|---|---|---|']
    for s in res.sessions:
        lines.append(f'| {s.name} | {session_season(w, s.index)} | {len(s.submaps)} | '
                     f'{np.mean([len(p) for p in s.submaps]):.0f} | {s.num_triangles} | '
                     f'{s.seconds:.1f} |')
    lines += ['', 'Timings (s): ' + ', '.join(f'{k} {v:.1f}' for k, v in res.timings_s.items()),
              '', '![world](world.png)', '', '![submaps](submaps.png)', '']
    if res.aerial is not None and len(res.aerial.tiles):
        lines += ['![aerial](aerial.png)', '']
    (out / 'summary.md').write_text('\n'.join(lines))
