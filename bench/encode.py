"""Encode latency of the HOTFLoc backbone + pooling on forest-like submaps.

Prints mean / p95 wall-clock latency (and process CPU time) of ``HOTFLoc.encode`` for 5k, 20k
and 60k-point submaps, the parameter count and the peak resident memory, plus the machine load
(the development box is shared: read the figures with the load average next to them).

    .venv/bin/python bench/encode.py [--threads 2] [--repeats 30] [--sizes 5000 20000 60000]
        [--config config/model_paper.yaml] [--weights W] [--train-batch 4] [--sim]
        [--omp-wait passive|active] [--precision fp32 bf16]

``--omp-wait`` sets OMP_WAIT_POLICY before torch starts (run the script directly, not through
``hotfloc bench``, where torch is already loaded): on a machine shared with other busy
processes, ``passive`` stops idle OpenMP threads from spinning (2 threads are otherwise many
times slower than 1 under load).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

if __name__ == '__main__' and '--omp-wait' in sys.argv:  # must precede the first torch import
    os.environ['OMP_WAIT_POLICY'] = sys.argv[sys.argv.index('--omp-wait') + 1].upper()

import torch  # noqa: E402
from _forest_cloud import forest_submap  # noqa: E402

from hotfloc_core.config import load_config  # noqa: E402
from hotfloc_core.model.network import HOTFLoc, load_network  # noqa: E402
from hotfloc_core.precision import PRECISIONS, describe, encode_dtype  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def sim_submaps(count: int) -> list[np.ndarray]:
    """Preprocessed submaps from the synthetic-forest simulator (eucalypt_dense preset)."""
    from hotfloc_core.config import PreprocessConfig
    from hotfloc_core.preprocess import Preprocessor
    from hotfloc_core.sim.generate import simulate

    res = simulate('eucalypt_dense', seed=3, num_sessions=1, num_submaps=count, aerial=False)
    pre = Preprocessor.from_config(PreprocessConfig())
    return [pre(s) for s in res.sessions[0].submaps]


def time_encode(net: HOTFLoc, clouds: list[np.ndarray], repeats: int,
                autocast: torch.dtype | None = None) -> dict:
    tensors = [torch.from_numpy(c) for c in clouds]
    for c in tensors[:3]:
        net.encode([c], autocast)
    wall, cpu = [], []
    for i in range(repeats):
        c = tensors[i % len(tensors)]
        t0, c0 = time.perf_counter(), time.process_time()
        net.encode([c], autocast)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    enc = net.encode([tensors[0]])
    return {'mean_ms': 1e3 * float(np.mean(wall)), 'p95_ms': 1e3 * percentile(wall, 95),
            'min_ms': 1e3 * min(wall), 'cpu_ms': 1e3 * float(np.mean(cpu)),
            'octants': [len(lv) for lv in enc.levels], 'peak_rss_mb': peak_rss_mb()}


def time_train_step(net: HOTFLoc, clouds: list[np.ndarray], repeats: int) -> float:
    """Mean seconds of one forward + backward over a batch of clouds (training mode)."""
    net.train()
    tensors = [torch.from_numpy(c) for c in clouds]
    times = []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        enc = net(tensors)
        loss = enc.global_desc.sum() + sum(lv.feats.square().mean() for lv in enc.levels)
        loss.backward()
        net.zero_grad(set_to_none=True)
        if i:
            times.append(time.perf_counter() - t0)
    net.eval()
    return float(np.mean(times))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--repeats', type=int, default=30)
    ap.add_argument('--sizes', type=int, nargs='+', default=[5000, 20000, 60000])
    ap.add_argument('--config', default=None, help='YAML with a model: section (default tree)')
    ap.add_argument('--weights', default=None, help='weights file (default: random init)')
    ap.add_argument('--train-batch', type=int, default=0,
                    help='also time forward+backward of this many 20k-point clouds')
    ap.add_argument('--sim', action='store_true', help='also time simulator submaps')
    ap.add_argument('--precision', nargs='+', default=['fp32'], choices=PRECISIONS,
                    help='runtime.precision values to time, interleaved per size (auto = what '
                         'this CPU gets); e.g. --precision fp32 bf16')
    ap.add_argument('--omp-wait', choices=('passive', 'active'), default=None,
                    help='OMP_WAIT_POLICY for this run (default: the environment)')
    args = ap.parse_args()

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.weights:
        net = load_network(args.weights)
    else:
        cfg = load_config(args.config)
        net = HOTFLoc.from_config(cfg.model, heads=False).eval()
    head = net.pooling if net.pooling is not None else net.polar   # the descriptor's module
    count = sum(p.numel() for p in net.backbone.parameters())
    count += sum(p.numel() for p in head.parameters())
    print(f'model {net.model_cfg.name}: channels {net.level_dims}, '
          f'blocks {net.model_cfg.backbone.num_blocks}, backbone+descriptor {count / 1e6:.2f} M '
          f'parameters; torch {torch.__version__}, {args.threads} threads, '
          f"{os.cpu_count()} CPUs, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '-')}")
    print(f'load average before: {os.getloadavg()[0]:.2f}; RSS after model build '
          f'{peak_rss_mb():.0f} MB')
    dtypes = [(p, encode_dtype(p, 'cpu')) for p in args.precision]
    print('| points | precision | octants per level | mean ms | p95 ms | min ms | CPU ms | '
          'peak RSS MB |')
    print('|---|---|---|---|---|---|---|---|')
    sets = [(str(n), [forest_submap(n, seed=s) for s in range(5)]) for n in args.sizes]
    if args.sim:
        clouds = sim_submaps(5)
        sets.append((f'sim {clouds[0].shape[0]}', clouds))
    for label, clouds in sets:
        for name, dtype in dtypes:
            r = time_encode(net, clouds, args.repeats, dtype)
            print(f"| {label} | {name} ({describe(dtype)}) | {'/'.join(map(str, r['octants']))} "
                  f"| {r['mean_ms']:.1f} | {r['p95_ms']:.1f} | {r['min_ms']:.1f} | "
                  f"{r['cpu_ms']:.1f} | {r['peak_rss_mb']:.0f} |", flush=True)
    if args.train_batch:
        clouds = [forest_submap(20000, seed=s) for s in range(args.train_batch)]
        sec = time_train_step(net, clouds, 3)
        print(f'train step (forward + backward, batch {args.train_batch} x 20k points): '
              f'{sec * 1e3:.0f} ms')
    print(f'load average after: {os.getloadavg()[0]:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
