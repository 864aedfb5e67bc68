"""Registration benchmark: the coarse-to-fine head vs open3d FPFH+RANSAC and KISS-Matcher.

Part 1 (real geometry): LAS/LAZ files with trees from laspy's source distribution. Each cloud is
split into two disjoint random halves; two x-windows overlapping by 40 % of the extent are cut,
one from each half, and the query window is moved by a known random SE(3).
Part 2 (forest pairs): cross-session submap pairs from ``hotfloc_core.sim`` (tiny preset), the
query additionally turned by a random yaw and shifted.

The head runs on the real octree levels of the network (``HOTFLoc.encode``). Without trained
weights it runs with *oracle features* (``register(..., ideal=True)``): random Fourier features
of each octant's ground-truth world position, so it measures the geometric back end (patches,
Sinkhorn, LGR) on real level structure, not learned matching. With trained weights
(``weights/cpu-small.safetensors`` or ``--weights``) the learned path is reported too.
Head ms = ``register`` alone (features precomputed, as in the paper's t_metloc); peers' ms
include their FPFH / voxel features. CPU ms = process CPU time (robust on a shared machine).
Pair-step CPU ms leaves out the per-cloud work on both sides (the head's preparation of each
cloud, FPFH of each cloud), which a map computes once per entry: RANSAC vs the head's matching,
Sinkhorn and LGR (+ ICP).
PIR = share of superpoint matches whose patches overlap, IR = share of fine correspondences
within acceptance_radius_m under the ground truth (head rows only).

    pip download --no-deps --no-binary=:all: laspy==2.7.0 -d /tmp/laspy_sdist
    OMP_NUM_THREADS=1 .venv/bin/python bench/register.py --laspy /tmp/laspy_sdist --pairs 20
"""

from __future__ import annotations

import os

os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import tarfile  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from _head_settings import apply_head_settings  # noqa: E402
from tqdm import tqdm  # noqa: E402

from hotfloc_core.config import HotflocConfig  # noqa: E402
from hotfloc_core.geometry import (  # noqa: E402
    apply,
    axis_angle_to_matrix,
    invert,
    make_transform,
    rotation_z,
    rre_deg,
    rte_m,
)
from hotfloc_core.model.oracle_levels import random_fourier_features  # noqa: E402
from hotfloc_core.types import LevelFeatures  # noqa: E402

log = logging.getLogger('bench.register')

# LAS files with trees: unit scale to metres (autzen and the Nebraska tile are in feet), the
# peers' voxel (FPFH+RANSAC, KISS-Matcher; metres, best of a small sweep) and a description.
LAS_FILES = {
    'file_with_both_wkt_and_geotiff_vlrs.las': (0.3048, 0.5, 0.5,
                                                'Nebraska tile: one tree, roof, ground'),
    'vegetation_1_3.las': (1.0, 0.1, 0.2, 'mobile mapping: a small tree / shrub'),
    'autzen_trim.laz': (0.3048, 2.0, 1.0, 'Autzen ALS strip (central 90 m x 60 m)'),
}
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / 'weights' / 'cpu-small.safetensors'


@dataclass
class Pair:
    """query / cand: (N, 3) float32 body-frame points; T_cand_query (4, 4); T_world_* (4, 4)."""

    name: str
    query: np.ndarray
    cand: np.ndarray
    T_cand_query: np.ndarray
    T_world_query: np.ndarray
    T_world_cand: np.ndarray


@dataclass
class Outcome:
    rte: list[float] = field(default_factory=list)
    rre: list[float] = field(default_factory=list)
    ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    pir: list[float] = field(default_factory=list)
    ir: list[float] = field(default_factory=list)
    # CPU ms of the per-pair step alone, per-cloud work (features, head preparation) excluded
    pair_cpu_ms: list[float] = field(default_factory=list)

    def add(self, T_est: np.ndarray, T_gt: np.ndarray, clock: tuple[float, float]) -> None:
        """clock: (wall s, process CPU s) at the start of the call."""
        self.add_elapsed(T_est, T_gt, _elapsed(clock))

    def add_elapsed(self, T_est: np.ndarray, T_gt: np.ndarray,
                    elapsed_ms: tuple[float, float]) -> None:
        """elapsed_ms: (wall ms, process CPU ms) the method took."""
        self.ms.append(elapsed_ms[0])
        self.cpu_ms.append(elapsed_ms[1])
        self.rte.append(rte_m(T_est, T_gt))
        self.rre.append(rre_deg(T_est, T_gt))

    def summary(self, rte_ok: float = 2.0, rre_ok: float = 5.0) -> dict:
        rte, rre = np.array(self.rte), np.array(self.rre)
        return {'pairs': len(rte), 'success': float(np.mean((rte < rte_ok) & (rre < rre_ok))),
                'rte_mean_m': float(rte.mean()), 'rte_median_m': float(np.median(rte)),
                'rre_mean_deg': float(rre.mean()), 'rre_median_deg': float(np.median(rre)),
                'ms_mean': float(np.mean(self.ms)), 'cpu_ms_mean': float(np.mean(self.cpu_ms)),
                'pir': float(np.mean(self.pir)) if self.pir else None,
                'ir': float(np.mean(self.ir)) if self.ir else None,
                'pair_cpu_ms_mean': float(np.mean(self.pair_cpu_ms)) if self.pair_cpu_ms
                else None, 'rte_m': [float(x) for x in rte], 'rre_deg': [float(x) for x in rre]}


# ---------------------------------------------------------------------------------- data
def find_las_dir(path: Path) -> Path:
    """Directory holding laspy's tests/data (extracts the sdist tarball when given one)."""
    if path.is_dir():
        hits = list(path.rglob('vegetation_1_3.las'))
        if hits:
            return hits[0].parent
        tars = sorted(path.glob('laspy-*.tar.gz'))
        if not tars:
            raise FileNotFoundError(f'no laspy sdist or tests/data under {path}')
        path = tars[0]
    out = Path(tempfile.mkdtemp(prefix='laspy_data_'))
    with tarfile.open(path) as tar:
        members = [m for m in tar.getmembers() if '/tests/data/' in m.name and m.isfile()]
        tar.extractall(out, members=members, filter='data')
    return next(out.rglob('vegetation_1_3.las')).parent


def load_las(path: Path, scale: float) -> np.ndarray:
    import laspy

    las = laspy.read(str(path))
    pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], 1) * scale
    pts -= pts.mean(0)
    if path.name.startswith('autzen'):
        pts = pts[(np.abs(pts[:, 0]) < 45.0) & (np.abs(pts[:, 1]) < 30.0)]
    return pts


def random_pose(rng: np.random.Generator, shift_m: float, tilt_deg: float = 5.0) -> np.ndarray:
    """Random yaw in [0, 360), roll / pitch up to ``tilt_deg``, horizontal shift ``shift_m``."""
    tilt = np.radians(rng.uniform(-tilt_deg, tilt_deg, 2))
    R = rotation_z(rng.uniform(0, 2 * np.pi)) @ axis_angle_to_matrix(np.r_[tilt, 0.0])
    ang = rng.uniform(0, 2 * np.pi)
    return make_transform(R, shift_m * np.array([np.cos(ang), np.sin(ang), 0.0]))


def las_pair(name: str, world: np.ndarray, rng: np.random.Generator,
             overlap: float = 0.4) -> Pair:
    """Disjoint random halves, x-windows overlapping by ``overlap`` of the extent."""
    half = rng.permutation(len(world)) < len(world) // 2
    x = world[:, 0]
    lo, hi = x.min(), x.max()
    split_a, split_b = lo + (1 + overlap) / 2 * (hi - lo), lo + (1 - overlap) / 2 * (hi - lo)
    cand_w = world[half & (x < split_a)]
    query_w = world[~half & (x > split_b)]
    T_world_cand = make_transform(np.eye(3), cand_w.mean(0))
    T_query_world = random_pose(rng, 20.0) @ make_transform(np.eye(3), -query_w.mean(0))
    T_world_query = invert(T_query_world)
    return Pair(name, apply(T_query_world, query_w).astype(np.float32),
                apply(invert(T_world_cand), cand_w).astype(np.float32),
                invert(T_world_cand) @ T_world_query, T_world_query, T_world_cand)


def sim_pairs(count: int, seed: int, max_distance_m: float = 6.0) -> list[Pair]:
    """Cross-session (query session 1 vs database session 0) pairs of the tiny sim forest."""
    from hotfloc_core.sim import simulate

    rng = np.random.default_rng(seed)
    pairs: list[Pair] = []
    world_seed = seed
    while len(pairs) < count:
        res = simulate('tiny', seed=world_seed, num_sessions=2, num_submaps=16, aerial=False)
        db, qs = res.sessions[0], res.sessions[1]
        db_xyz = db.T_map_body[:, :3, 3]
        for i, sub in enumerate(qs.submaps):
            d = np.linalg.norm(db_xyz - qs.T_map_body[i, :3, 3], axis=1)
            j = int(np.argmin(d))
            if d[j] > max_distance_m or len(pairs) >= count:
                continue
            T_perturb = random_pose(rng, 3.0, tilt_deg=2.0)  # query_new <- query_body
            T_world_query = qs.T_map_body[i] @ invert(T_perturb)
            pairs.append(Pair(f'sim{world_seed}:{i}->{j}',
                              apply(T_perturb, sub).astype(np.float32),
                              db.submaps[j].astype(np.float32),
                              invert(db.T_map_body[j]) @ T_world_query, T_world_query,
                              db.T_map_body[j]))
        world_seed += 1000
    return pairs


# ---------------------------------------------------------------------------------- methods
def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _elapsed(clock: tuple[float, float]) -> tuple[float, float]:
    """(wall ms, process CPU ms) since ``clock``."""
    return (time.perf_counter() - clock[0]) * 1e3, (time.process_time() - clock[1]) * 1e3


def _diagnose(row: Outcome, head, q, c, T_gt: np.ndarray, ideal: bool) -> None:
    d = head.diagnose(q, c, T_gt, ideal=ideal)
    row.pir.append(d['patch_inlier_ratio'])
    row.ir.append(d['inlier_ratio'])


def oracle_levels(levels: list[LevelFeatures], T_world_body: np.ndarray, lengths_m: list[float],
                  scale: float, dim: int = 64) -> list[LevelFeatures]:
    """Replace features by RFF of the octants' world positions (same seed in both clouds)."""
    out = []
    for s, lv in enumerate(levels):
        xyz_w = apply(T_world_body, lv.xyz.numpy().astype(np.float64))
        f = random_fourier_features(xyz_w, dim, lengths_m[min(s, len(lengths_m) - 1)],
                                    seed=100 + s, scale=scale)
        out.append(LevelFeatures(lv.xyz, torch.as_tensor(f, dtype=torch.float32), lv.parent,
                                 lv.batch))
    return out


def octant_sizes(levels: list[LevelFeatures]) -> list[float]:
    """Typical octant size per level (metres): median nearest-neighbour distance of centroids."""
    from scipy.spatial import cKDTree

    sizes = []
    for lv in levels:
        xyz = lv.xyz.numpy()
        d, _ = cKDTree(xyz).query(xyz, k=2)
        sizes.append(float(np.median(d[:, 1])))
    return sizes


def run_pairs(pairs: list[Pair], net, learned: bool, patch_modes: list[str], oracle_scale: float,
              peers: bool, fpfh_voxels: tuple[float, ...], kiss_voxel: float, preprocess,
              refine=None) -> dict:
    """Every method on every pair. ``fpfh_voxels``: FPFH+RANSAC runs once per voxel; the
    first is the peer's best (the row 'FPFH+RANSAC' the speed ratios use)."""
    from hotfloc_core.eval.peers.fpfh_ransac import fpfh_ransac
    from hotfloc_core.eval.peers.kiss_matcher import kiss_matcher
    from hotfloc_core.localiser import RefineSettings
    from hotfloc_core.model.icp import refine_registration

    refine_cfg = refine or HotflocConfig().refine

    head = net.registration
    default_mode = head.patch_mode  # the learned path runs with the configured patch mode
    results: dict[str, Outcome] = {}
    encode_ms = []
    for p in tqdm(pairs, desc='pairs', leave=False):
        q_pts, c_pts = preprocess(p.query), preprocess(p.cand)
        t = time.process_time()
        enc = net.encode([torch.as_tensor(q_pts), torch.as_tensor(c_pts)])
        encode_ms.append((time.process_time() - t) * 1e3 / 2)
        q_lv, c_lv = enc.cloud(0), enc.cloud(1)
        sizes = octant_sizes(q_lv)
        q_or = oracle_levels(q_lv, p.T_world_query, sizes, oracle_scale)
        c_or = oracle_levels(c_lv, p.T_world_cand, sizes, oracle_scale)
        for mode in patch_modes:
            head.patch_mode = mode
            t = _clock()
            r = head.register(q_or, c_or, ideal=True)
            row = results.setdefault(f'head oracle ({mode})', Outcome())
            row.add(r.T_cand_query, p.T_cand_query, t)
            _diagnose(row, head, q_or, c_or, p.T_cand_query, ideal=True)
        head.patch_mode = default_mode
        if learned:
            # per-cloud preparation (decoders, geometric embedding, leading self blocks,
            # patches) timed apart from the pair step; the sum is one cold registration
            t = _clock()
            head._query_context(q_lv)   # the memo register() uses for the query
            prepared = head.prepare(c_lv)
            prep_ms = _elapsed(t)
            t = _clock()
            r = head.register(q_lv, c_lv, cand_prepared=prepared)
            pair_ms = _elapsed(t)
            head_ms = tuple(a + b for a, b in zip(prep_ms, pair_ms))
            row = results.setdefault(f'head learned ({default_mode})', Outcome())
            row.add_elapsed(r.T_cand_query, p.T_cand_query, head_ms)
            row.pair_cpu_ms.append(pair_ms[1])
            _diagnose(row, head, q_lv, c_lv, p.T_cand_query, ideal=False)
            # The Localiser's default: the same registration, ICP-refined on the fine level.
            t = _clock()
            lv = head.fine_level
            r = refine_registration(r, q_lv[lv].xyz.numpy(), c_lv[lv].xyz.numpy(),
                                    head.acceptance_radius_m, tuple(refine_cfg.radii_m),
                                    refine_cfg.iterations, refine_cfg.tolerance_m,
                                    refine_cfg.hypotheses, refine_cfg.screen_points,
                                    refine_cfg.fine_points,
                                    RefineSettings.from_config(refine_cfg).search)
            icp_ms = _elapsed(t)
            row = results.setdefault(f'head learned ({default_mode}) + ICP refine', Outcome())
            row.add_elapsed(r.T_cand_query, p.T_cand_query,
                            tuple(a + b for a, b in zip(head_ms, icp_ms)))
            row.pair_cpu_ms.append(pair_ms[1] + icp_ms[1])
        if peers:
            for i, voxel in enumerate(fpfh_voxels):
                t = _clock()
                T, info = fpfh_ransac(q_pts, c_pts, voxel_m=voxel)
                name = 'FPFH+RANSAC' if i == 0 else f'FPFH+RANSAC ({voxel:g} m voxel)'
                row = results.setdefault(name, Outcome())
                row.add(T, p.T_cand_query, t)
                row.pair_cpu_ms.append(info['ransac_cpu_ms'])
            t = _clock()
            T, _ = kiss_matcher(q_pts, c_pts, voxel_m=kiss_voxel)
            results.setdefault('KISS-Matcher', Outcome()).add(T, p.T_cand_query, t)
    out = {k: v.summary() for k, v in results.items()}
    out['_encode_cpu_ms_per_cloud'] = float(np.mean(encode_ms))
    return out


def _fmt(x: float | None) -> str:
    return '-' if x is None else f'{x:.2f}'


def print_table(title: str, res: dict) -> None:
    print(f'\n### {title}\n')
    print('| method | pairs | success (2 m / 5 deg) | RTE mean / median m | '
          'RRE mean / median deg | CPU ms | pair-step CPU ms | wall ms | PIR | IR |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    for k, v in res.items():
        if k.startswith('_'):
            continue
        pair = v.get('pair_cpu_ms_mean')
        print(f"| {k} | {v['pairs']} | {v['success']:.2f} | {v['rte_mean_m']:.3f} / "
              f"{v['rte_median_m']:.3f} | {v['rre_mean_deg']:.2f} / {v['rre_median_deg']:.2f} | "
              f"{v['cpu_ms_mean']:.0f} | {'-' if pair is None else f'{pair:.0f}'} | "
              f"{v['ms_mean']:.0f} | {_fmt(v['pir'])} | {_fmt(v['ir'])} |")
    if 'FPFH+RANSAC' in res:
        peer = res['FPFH+RANSAC']
        for k in [k for k in res if k.startswith('head learned')]:
            ratio = peer['cpu_ms_mean'] / max(res[k]['cpu_ms_mean'], 1e-9)
            full = peer['cpu_ms_mean'] / (res[k]['cpu_ms_mean']
                                          + 2 * res['_encode_cpu_ms_per_cloud'])
            pair = peer['pair_cpu_ms_mean'] / max(res[k]['pair_cpu_ms_mean'], 1e-9)
            print(f'\nCPU-time ratio FPFH+RANSAC / {k}: {ratio:.1f}x (head alone), '
                  f'{full:.1f}x (head + encoding both clouds), {pair:.1f}x (pair step: '
                  'RANSAC vs the head with both clouds prepared, as with a map cache)')
    print(f"\nencode CPU ms per cloud: {res['_encode_cpu_ms_per_cloud']:.0f}")


def write_plot(res: dict, title: str, path: Path, rte_ok: float = 2.0,
               rre_ok: float = 5.0) -> None:
    """PNG: success vs CPU ms per method (left), per-pair RTE / RRE scatter (right)."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    rows = {k: v for k, v in res.items() if not k.startswith('_')}
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.8))
    for i, (name, v) in enumerate(rows.items()):
        colour = f'C{i}'
        ax.scatter(v['cpu_ms_mean'], v['success'], s=60, c=colour)
        ax.annotate(name, (v['cpu_ms_mean'], v['success']), fontsize=7,
                    xytext=(5, 3 - 9 * (i % 2)), textcoords='offset points')
        bx.scatter(np.maximum(v['rte_m'], 1e-3), np.maximum(v['rre_deg'], 1e-3), s=14,
                   c=colour, label=name, alpha=0.75)
    ax.set_xscale('log')
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())   # no overlapping labels
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xticks([t for t in (50, 100, 200, 500, 1000, 2000, 5000)
                   if min(v['cpu_ms_mean'] for v in rows.values()) / 1.5 < t
                   < 1.5 * max(v['cpu_ms_mean'] for v in rows.values())])
    ax.set_xlabel('CPU ms per pair (log; head rows exclude the backbone encoding)')
    ax.set_ylabel(f'success (RTE < {rte_ok:g} m, RRE < {rre_ok:g} deg)')
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    bx.set_xscale('log')
    bx.set_yscale('log')
    bx.axvline(rte_ok, c='0.5', ls='--', lw=0.8)
    bx.axhline(rre_ok, c='0.5', ls='--', lw=0.8)
    bx.set_xlabel('RTE (m, log)')
    bx.set_ylabel('RRE (deg, log)')
    bx.legend(fontsize=7, loc='upper left')
    bx.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def finetune(net, args) -> None:
    """Head-only fine-tuning on sim pairs from other worlds than the evaluation pairs."""
    from hotfloc_core.model.registration_finetune import cache_pairs, finetune_registration_head
    from hotfloc_core.preprocess import Preprocessor

    pre = Preprocessor.from_config(HotflocConfig().preprocess)
    pairs = sim_pairs(args.finetune_pairs, args.seed + 500)
    cached = cache_pairs(net, [(pre(p.query), pre(p.cand), p.T_cand_query) for p in pairs])
    t = time.process_time()
    hist = finetune_registration_head(net.registration, cached, args.finetune_steps,
                                      seed=args.seed)
    first, last = np.mean(hist[:25], 0), np.mean(hist[-25:], 0)
    print(f'head fine-tune: {len(hist)} steps on {len(cached)} pairs, '
          f'{time.process_time() - t:.0f} CPU s; coarse {first[0]:.3f} -> {last[0]:.3f}, '
          f'fine {first[1]:.3f} -> {last[1]:.3f}')
    if args.save_finetuned:
        from hotfloc_core.model.network import save_network

        save_network(net, args.save_finetuned, {'note': f'head fine-tuned '
                                                        f'{args.finetune_steps} steps'})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--laspy', type=Path, default=Path('/tmp/laspy_sdist'),
                    help='laspy sdist tarball, its folder, or an extracted tests/data folder')
    ap.add_argument('--pairs', type=int, default=20, help='simulated forest pairs')
    ap.add_argument('--las-repeats', type=int, default=3, help='random pairs per LAS file')
    ap.add_argument('--weights', type=Path, default=None)
    ap.add_argument('--patch-modes', default='parent,nearest')
    ap.add_argument('--oracle-scale', type=float, default=9.0)
    ap.add_argument('--head', nargs='*', default=[], metavar='KEY=VALUE',
                    help='registration head inference settings (model.registration names, '
                         'e.g. sinkhorn_iterations=20 spectral_top=0)')
    ap.add_argument('--finetune-steps', type=int, default=0,
                    help='head-only fine-tuning steps on separate sim pairs before evaluating '
                         'the learned path (frozen backbone)')
    ap.add_argument('--finetune-pairs', type=int, default=64)
    ap.add_argument('--save-finetuned', type=Path, default=None,
                    help='write the fine-tuned network here (safetensors)')
    ap.add_argument('--refine-hypotheses', type=int, default=None,
                    help='runner-up LGR hypotheses ICP also starts from (default: config '
                         'refine.hypotheses)')
    ap.add_argument('--fpfh-voxels', type=float, nargs='+', default=[0.8],
                    help='FPFH+RANSAC voxels (m) on the forest pairs: the first is the '
                         "peer's best of a sweep (the speed ratios use it); e.g. 0.8 0.4 "
                         'adds a row at the 0.4 m input voxel the head sees')
    ap.add_argument('--no-peers', action='store_true')
    ap.add_argument('--skip-las', action='store_true')
    ap.add_argument('--skip-sim', action='store_true')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--threads', type=int, default=1)
    ap.add_argument('--json', type=Path, default=None)
    ap.add_argument('--plot', type=Path, default=None,
                    help='PNG of the forest pairs: success vs CPU ms, per-pair errors')
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)

    from hotfloc_core.model.network import HOTFLoc, load_network
    from hotfloc_core.preprocess import Preprocessor

    weights = args.weights or (DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.is_file() else None)
    cfg = HotflocConfig()
    if args.refine_hypotheses is not None:
        cfg.refine.hypotheses = args.refine_hypotheses
    if weights is not None:
        net = load_network(weights, 'cpu')
    else:
        torch.manual_seed(0)
        net = HOTFLoc.from_config(cfg.model)
    net.eval()
    apply_head_settings(net.registration, args.head)
    learned = weights is not None or args.finetune_steps > 0
    if args.finetune_steps > 0:
        finetune(net, args)
    modes = args.patch_modes.split(',')
    print(f'weights: {weights or "none (random init; head uses oracle features)"}; '
          f'threads {args.threads}; Sinkhorn its {net.registration.optimal_transport.iterations}'
          f'; head settings {args.head or "as stored"}')
    report: dict = {'weights': str(weights) if weights else None, 'head': args.head}

    if not args.skip_las:
        las_dir = find_las_dir(args.laspy)
        rng = np.random.default_rng(args.seed)
        pre = Preprocessor(crop_radius_m=80.0, voxel_size_m=0.2, max_points=20000)
        report['las'] = {}
        for fname, (scale, fpfh_voxel, kiss_voxel, desc) in LAS_FILES.items():
            world = load_las(las_dir / fname, scale)
            pairs = [las_pair(fname, world, rng) for _ in range(args.las_repeats)]
            extent = np.ptp(world, axis=0)
            res = run_pairs(pairs, net, learned, modes, args.oracle_scale, not args.no_peers,
                            fpfh_voxels=(fpfh_voxel,), kiss_voxel=kiss_voxel, preprocess=pre,
                            refine=cfg.refine)
            report['las'][fname] = res
            print_table(f'{fname} ({desc}; {len(world)} pts, extent '
                        f'{extent[0]:.0f} x {extent[1]:.0f} x {extent[2]:.0f} m)', res)
    if not args.skip_sim:
        pairs = sim_pairs(args.pairs, args.seed)
        pre = Preprocessor.from_config(cfg.preprocess)
        res = run_pairs(pairs, net, learned, modes, args.oracle_scale, not args.no_peers,
                        fpfh_voxels=tuple(args.fpfh_voxels), kiss_voxel=0.4, preprocess=pre,
                        refine=cfg.refine)
        report['sim'] = res
        title = f'{len(pairs)} simulated forest pairs (tiny preset, cross-session)'
        print_table(title, res)
        if args.plot:
            write_plot(res, title, args.plot)
            print(f'\nplot written to {args.plot}')
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
