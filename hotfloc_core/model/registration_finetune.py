"""Head-only training of the registration head on a frozen backbone (cheap on CPU).

The backbone runs once per pair (no autograd) and its levels are cached; each step then costs one
``training_losses`` forward + backward of the head alone (~0.2 CPU s at ~1.5k fine / 130 coarse
octants), so thousands of steps fit where end-to-end steps cost ~10 s. Measured on simulated
forest pairs: held-out patch inlier ratio 0.04 -> 0.2 and fine inlier ratio 0.01 -> 0.04 within
750 steps, i.e. the head needs far more pair updates than a short joint schedule gives it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.errors import HotflocError
from hotfloc_core.types import LevelFeatures

log = logging.getLogger(__name__)


@dataclass
class CachedPair:
    """Frozen backbone levels of one registration pair and its (4, 4) float64 T_cand_query."""

    query: list[LevelFeatures]
    cand: list[LevelFeatures]
    T_cand_query: np.ndarray


def random_pairs(data, n: int, radius_m: float, seed: int, shift_m: float
                 ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """n (query points (N, 3), cand points (M, 3), (4, 4) T_cand_query) pairs of a SubmapSet:
    submaps of different sessions within ``radius_m`` (world frame), the query turned by a
    random yaw about its origin and shifted up to ``shift_m`` in x and y (folded into the
    ground truth); seeded, anchors drawn with replacement only when there are fewer than n."""
    from hotfloc_core.geometry import invert, make_transform, rotation_z

    rng = np.random.default_rng(seed)
    near = data.neighbours(radius_m)
    anchors = [i for i in range(len(data))
               if any(data.session[j] != data.session[i] for j in near[i])]
    if not anchors:
        raise HotflocError(f'no cross-session submap pairs within {radius_m:g} m in the data')
    out = []
    for a in rng.choice(anchors, size=n, replace=len(anchors) < n):
        others = [j for j in near[a] if data.session[j] != data.session[a]]
        c = int(rng.choice(others))
        T_aug = make_transform(rotation_z(rng.uniform(-np.pi, np.pi)),
                               [*rng.uniform(-shift_m, shift_m, 2), 0.0])
        q = (data.points[a] @ T_aug[:3, :3].T + T_aug[:3, 3]).astype(np.float32)
        out.append((q, data.points[c], data.T_cand_query(c, int(a)) @ invert(T_aug)))
    return out


def _detached(levels: list[LevelFeatures]) -> list[LevelFeatures]:
    # clone() turns inference-mode tensors into normal ones usable under autograd
    return [LevelFeatures(lv.xyz.clone(), lv.feats.clone(), lv.parent.clone(), lv.batch.clone())
            for lv in levels]


def cache_pairs(network, pairs: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                progress: bool = True) -> list[CachedPair]:
    """Encode (query points (N, 3), cand points (M, 3), T_cand_query (4, 4)) pairs once."""
    out = []
    for q, c, T in tqdm(pairs, desc='encode pairs', disable=not progress, leave=False):
        enc = network.encode([torch.as_tensor(q, dtype=torch.float32),
                              torch.as_tensor(c, dtype=torch.float32)])
        out.append(CachedPair(_detached(enc.cloud(0)), _detached(enc.cloud(1)),
                              np.asarray(T, dtype=np.float64)))
    return out


def finetune_registration_head(head: torch.nn.Module, pairs: list[CachedPair], steps: int,
                               lr: float = 2e-3, weight_coarse: float = 1.0,
                               weight_fine: float = 1.0, seed: int = 0,
                               progress: bool = True) -> list[tuple[float, float]]:
    """Adam on the head's parameters only, cycling through ``pairs`` in a seeded random order.

    Returns the (coarse, fine) loss of every step. Pairs whose losses raise a HotflocError are
    skipped. The head is left in eval mode.
    """
    if not pairs:
        raise ValueError('finetune_registration_head needs at least one pair')
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    head.train()
    history: list[tuple[float, float]] = []
    order = rng.permutation(len(pairs))
    bar = tqdm(range(steps), desc='head fine-tune', disable=not progress, leave=False)
    for step in bar:
        if step and step % len(pairs) == 0:
            order = rng.permutation(len(pairs))
        p = pairs[int(order[step % len(pairs)])]
        try:
            out = head.training_losses(p.query, p.cand, torch.as_tensor(p.T_cand_query))
        except HotflocError as exc:
            log.debug('pair skipped: %s', exc)
            continue
        loss = weight_coarse * out['coarse'] + weight_fine * out['fine']
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append((float(out['coarse'].detach()), float(out['fine'].detach())))
        if progress and step % 25 == 0:
            bar.set_postfix(coarse=f'{history[-1][0]:.3f}', fine=f'{history[-1][1]:.3f}')
    head.eval()
    return history
