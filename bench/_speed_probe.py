"""A fixed CPU workload printed next to benchmark timings: this VM's speed drifts (the same
code measured 138, 174 and 210 ms per held-out submap within one day, with the load average
below 1), so a timing is read against the probe taken in the same minutes.

``probe()`` times one thread of float32 matmuls (the encoder's and the registration head's
kind of work) and cKDTree build + query rounds (ICP's and the fitness's kind); the text gives
both as ratios to REFERENCE, the probe of 2026-12-24 16:31 (a fast phase of the 2-core AMD EPYC
VM): x1.25 means the machine ran 25 % slower than then.
"""

from __future__ import annotations

import os
import time

import numpy as np

# (matmul ms, KD-tree ms) on the 2-core AMD EPYC VM, 2026-12-24 16:31, load 0.4
REFERENCE_MS = (268.0, 60.0)


def probe() -> tuple[float, float]:
    """(matmul ms, KD-tree ms): 50 x (4000, 256) @ (256, 256) float32 on one torch thread, and
    5 x cKDTree build + 1-NN query of 20k uniform points; best of 2 each."""
    import torch
    from scipy.spatial import cKDTree

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        gen = torch.Generator().manual_seed(0)
        a, x = torch.randn(256, 256, generator=gen), torch.randn(4000, 256, generator=gen)
        pts = np.random.default_rng(0).random((20000, 3))
        mm, kd = [], []
        for _ in range(2):
            t0 = time.perf_counter()
            for _ in range(50):
                x @ a
            mm.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            for _ in range(5):
                cKDTree(pts).query(pts, k=1)
            kd.append((time.perf_counter() - t0) * 1e3)
        return min(mm), min(kd)
    finally:
        torch.set_num_threads(threads)


def load_and_probe_text() -> str:
    """'load average L; speed probe: ...': the line the benches print beside their timings."""
    return f'load average {os.getloadavg()[0]:.1f}; {probe_text()}'


def probe_text(times: tuple[float, float] | None = None) -> str:
    """'speed probe: matmul M ms (xR), KD-tree K ms (xR) of the 2026-12-24 reference'."""
    mm, kd = probe() if times is None else times
    return (f'speed probe: matmul {mm:.0f} ms (x{mm / REFERENCE_MS[0]:.2f}), KD-tree {kd:.0f} ms '
            f'(x{kd / REFERENCE_MS[1]:.2f}) of the 2026-12-24 reference')
