"""The local context stage of `hotfloc train` (``train.local_context.steps`` > 0).

Trains only ``net.local_context`` (model/local_context.py), the keypoint features SpectralGV
matches. It needs no backbone forward: keypoints and context are octant centroids, and the
head's inputs (the yaw-invariant context histograms, no learned part) are computed once per
submap for exactly the keypoints inference uses (``KeypointSet``); a step is the MLP alone.
Each step draws ``pairs`` submap pairs of one world within ``pair_radius_m`` (another session
when there is one); ``anchor_keypoints`` keypoints of the first are scored against every
keypoint of the second by a multi-positive InfoNCE in which keypoints within
``positive_radius_m`` in the world frame are positives, those beyond ``negative_radius_m``
negatives (both directions). No yaw augmentation: the inputs do not change under a yaw.

Validation (every ``val_every`` steps and at the end): SpectralGV with these features re-ranking
fixed top-k lists (the descriptor's, computed once), R@1 / R@5 with sgv's offset prior and
without it (``sgv_paper_*``), and the lists' own R@1.
Resumable: ``OUT/local_context_checkpoint.safetensors`` every ``train.checkpoint_every_s``;
``OUT/local_context_log.csv`` (every step, with samples/s), ``OUT/local_context_val_log.csv``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.train.checkpoint import load_checkpoint, restore_rng, save_checkpoint
from hotfloc_core.train.curves import CsvLog

log = logging.getLogger(__name__)

# Bump when context_inputs changes: it is part of the keypoint-context cache key.
INPUTS_VERSION = 1


@dataclass
class KeypointSet:
    """Per submap: keypoints (n, 3) float32 metres body frame (the capped level-``level``
    centroids SpectralGV uses) and the head's inputs for them (n, input_dim) float16; poses
    (E, 4, 4) float64 T_map_body; world, session (E,) int64."""

    keypoints: list[np.ndarray]
    inputs: list[torch.Tensor]
    poses: np.ndarray
    world: np.ndarray
    session: np.ndarray

    @classmethod
    def from_submaps(cls, data, backbone, head, level: int, max_points: int,
                     desc: str = 'keypoint contexts') -> KeypointSet:
        """``data``: a SubmapSet; ``backbone`` builds the same octree as inference."""
        from hotfloc_core.rerank.sgv import capped_keypoints

        kps, inputs = [], []
        depths = backbone.level_depths
        with torch.no_grad():
            for pts in tqdm(data.points, desc=desc, leave=False):
                tree = backbone.build_octree([torch.from_numpy(np.asarray(pts, np.float32))])
                kp = capped_keypoints(tree.levels[depths[level]].centroid_m, max_points)
                inputs.append(head.inputs(kp, tree.levels[depths[0]].centroid_m).half())
                kps.append(kp.numpy())
        return cls(kps, inputs, data.poses, data.world, data.session)

    @classmethod
    def cached(cls, data, backbone, head, level: int, max_points: int,
               cache_dir: str | Path) -> KeypointSet:
        """``from_submaps`` through an npz in ``cache_dir`` keyed by the submaps (a hash of
        every cloud and pose), the head's input settings, level and cap: a resumed or repeated
        run skips the ~10 min of context histograms."""
        import hashlib
        import json

        h = hashlib.sha1(json.dumps([INPUTS_VERSION, level, max_points, head.radius_m,
                                     head.rings, head.harmonics,
                                     head.band_edges_m.tolist()]).encode())
        h.update(np.ascontiguousarray(data.poses).tobytes())
        for pts in data.points:
            h.update(np.asarray(pts.shape).tobytes())
            h.update(np.ascontiguousarray(pts[::97]).tobytes())
        path = Path(cache_dir) / f'keypoint-contexts-{h.hexdigest()[:12]}.npz'
        if path.is_file():
            with np.load(path, allow_pickle=False) as z:
                off = z['offsets']
                kp, x = z['keypoints'], torch.from_numpy(z['inputs'])
                return cls([kp[off[i]:off[i + 1]] for i in range(len(off) - 1)],
                           [x[off[i]:off[i + 1]] for i in range(len(off) - 1)],
                           data.poses, data.world, data.session)
        out = cls.from_submaps(data, backbone, head, level, max_points)
        off = np.concatenate([[0], np.cumsum([len(k) for k in out.keypoints])])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix('.tmp.npz')
        np.savez(tmp, offsets=off, keypoints=np.concatenate(out.keypoints),
                 inputs=torch.cat(out.inputs).numpy())
        tmp.rename(path)
        return out

    @classmethod
    def from_levels(cls, levels: list, head, level: int, max_points: int, poses: np.ndarray,
                    world: np.ndarray, session: np.ndarray) -> KeypointSet:
        """From per-submap LevelFeatures lists (what ``net.encode`` or a map entry gives)."""
        from hotfloc_core.rerank.sgv import capped_keypoints

        kps, inputs = [], []
        with torch.no_grad():
            for lv in levels:
                kp = capped_keypoints(lv[level].xyz, max_points)
                inputs.append(head.inputs(kp, lv[0].xyz.float()).half())
                kps.append(kp.numpy())
        return cls(kps, inputs, poses, world, session)


def pair_lists(data: KeypointSet, radius_m: float) -> list[np.ndarray]:
    """Per entry, the other entries of its world within ``radius_m`` (positions only)."""
    from scipy.spatial import cKDTree

    out: list[np.ndarray] = [np.zeros(0, np.int64)] * len(data.poses)
    for w in np.unique(data.world):
        idx = np.flatnonzero(data.world == w)
        xyz = data.poses[idx, :3, 3]
        for a, nb in zip(idx, cKDTree(xyz).query_ball_point(xyz, radius_m)):
            nb = idx[np.asarray(nb, dtype=np.int64)]
            out[a] = nb[nb != a]
    return out


def keypoint_loss(fa: torch.Tensor, fb: torch.Tensor, d: torch.Tensor, pos_r: float,
                  neg_r: float, temperature: float) -> tuple[torch.Tensor, int]:
    """Multi-positive InfoNCE of keypoints a against b. fa (Ka, C), fb (Kb, C) unit rows;
    d (Ka, Kb) world-frame metres. Returns (mean loss over positive pairs, their number)."""
    pos, neg = d <= pos_r, d > neg_r
    sim = fa @ fb.T / temperature
    # a finite fill: a row without negatives would give NaN gradients through -inf
    neg_lse = torch.logsumexp(sim.masked_fill(~neg, -1e4), dim=1, keepdim=True)
    mask = pos & neg.any(1, keepdim=True)
    n = int(mask.sum())
    if n == 0:
        return sim.sum() * 0.0, 0
    # -log(e^s / (e^s + e^lse)) = softplus(lse - s); logaddexp's backward gave NaNs here
    return torch.nn.functional.softplus(neg_lse - sim)[mask].mean(), n


def _to_world(pose: np.ndarray, xyz: np.ndarray) -> np.ndarray:
    return xyz @ pose[:3, :3].T + pose[:3, 3]


class LocalContextTrainer:
    """Owns ``net.local_context``, its keypoint data and AdamW; ``cfg`` = train.local_context."""

    def __init__(self, lc_cfg, out_dir: str | Path, net, train: KeypointSet, seed: int,
                 checkpoint_every_s: float, val: tuple | None = None,
                 d_thresh_m: float = 3.0, offset_sigma_m: float = 0.0) -> None:
        self.cfg = lc_cfg
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.net, self.head = net, net.local_context
        self.train = train
        self.val = val          # (KeypointSet, lists (Q, k) entry ids, query ids, hit (Q, k))
        self.d_thresh_m = float(d_thresh_m)     # SpectralGV's, at validation
        self.offset_sigma_m = float(offset_sigma_m)
        self.rng = np.random.default_rng(seed)
        self.checkpoint_every_s = float(checkpoint_every_s)
        self.step = 0
        self.elapsed_s = 0.0
        self.pairs = pair_lists(train, lc_cfg.pair_radius_m)
        self.anchors = np.flatnonzero([len(p) > 0 for p in self.pairs])
        self.optimizer = torch.optim.AdamW(self.head.parameters(), lr=lc_cfg.lr,
                                           weight_decay=1e-4)
        self.log = CsvLog(self.out / 'local_context_log.csv')
        self.val_log = CsvLog(self.out / 'local_context_val_log.csv')
        self.last_val: dict | None = None

    @property
    def checkpoint_path(self) -> Path:
        return self.out / 'local_context_checkpoint.safetensors'

    def lr_at(self, step: int) -> float:
        warm = min(1.0, (step + 1) / 50)
        return self.cfg.lr * warm * 0.5 * (1 + math.cos(math.pi * step / self.cfg.steps))

    def _anchor_rows(self, i: int) -> np.ndarray:
        n = len(self.train.keypoints[i])
        cap = self.cfg.anchor_keypoints
        return np.arange(n) if n <= cap else self.rng.choice(n, cap, replace=False)

    def sample_pairs(self) -> list[tuple[int, int]]:
        out = []
        for a in self.rng.choice(self.anchors, self.cfg.pairs):
            cands = self.pairs[a]
            other = cands[self.train.session[cands] != self.train.session[a]]
            if len(other) and self.rng.random() < 0.75:
                cands = other
            out.append((int(a), int(self.rng.choice(cands))))
        return out

    def train_step(self) -> dict:
        self.head.train()
        for g in self.optimizer.param_groups:
            g['lr'] = self.lr_at(self.step)
        losses, n_pos, correct, total = [], 0, 0, 0
        pairs = self.sample_pairs()
        rows = [self._anchor_rows(a) for a, _ in pairs]
        # one MLP call for every cloud of the step (the ops are small: overhead dominates)
        parts = [self.train.inputs[a][torch.from_numpy(r)] for (a, _), r in zip(pairs, rows)] \
            + [self.train.inputs[b] for _, b in pairs]
        feats = self.head.embed(torch.cat(parts)).split([len(p) for p in parts])
        for k, ((a, b), r) in enumerate(zip(pairs, rows)):
            fa, fb = feats[k], feats[len(pairs) + k]
            wa = _to_world(self.train.poses[a], self.train.keypoints[a][r])
            wb = _to_world(self.train.poses[b], self.train.keypoints[b])
            d = torch.cdist(torch.from_numpy(wa).float(), torch.from_numpy(wb).float())
            for x, y, dd in ((fa, fb, d), (fb, fa, d.T)):
                loss, n = keypoint_loss(x, y, dd, self.cfg.positive_radius_m,
                                        self.cfg.negative_radius_m, self.cfg.temperature)
                if n:
                    losses.append(loss)
                    n_pos += n
            with torch.no_grad():
                has = d.min(1).values <= self.cfg.positive_radius_m
                nn_d = d.gather(1, (fa @ fb.T).argmax(1, keepdim=True))[:, 0]
                correct += int(((nn_d <= self.cfg.positive_radius_m) & has).sum())
                total += int(has.sum())
        loss = torch.stack(losses).mean() if losses else torch.zeros(())
        self.optimizer.zero_grad(set_to_none=True)
        if losses:
            loss.backward()
            self.optimizer.step()
        return {'loss': float(loss.detach()), 'positives': n_pos,
                'match_accuracy': correct / max(total, 1)}

    def validate(self) -> dict:
        """SpectralGV R@1 / R@5 on the fixed validation lists with the current features."""
        from hotfloc_core.rerank.sgv import sgv_fitness

        data, lists, queries, hit = self.val
        self.head.eval()
        feats: dict[int, tuple] = {}

        def side(i: int) -> tuple[torch.Tensor, torch.Tensor]:
            if i not in feats:
                feats[i] = (torch.from_numpy(data.keypoints[i]), self.head.embed(data.inputs[i]))
            return feats[i]

        ranked: dict[str, list] = {'sgv': [], 'sgv_paper': []}
        with torch.no_grad():
            for row, (q, cands) in enumerate(zip(queries, lists)):
                for name, sigma in (('sgv', self.offset_sigma_m), ('sgv_paper', 0.0)):
                    s = sgv_fitness(*side(int(q)), [side(int(c)) for c in cands],
                                    self.d_thresh_m, 5, sigma).numpy()
                    ranked[name].append(hit[row][np.argsort(-s, kind='stable')])
        out = {}
        for name, rows in ranked.items():
            h = np.stack(rows)
            out[f'{name}_recall_at_1'] = float(h[:, 0].mean())
            out[f'{name}_recall_at_5'] = float(h[:, :5].any(1).mean())
        out['list_recall_at_1'] = float(hit[:, 0].mean())
        return out

    def request_stop(self) -> None:
        self._stop = True

    def run(self, resume: bool = False, max_minutes: float | None = None) -> None:
        """Train to ``steps`` (or for ``max_minutes``), checkpointing; resumable."""
        if resume and self.checkpoint_path.is_file():
            self._load()
        self._stop = False
        start = last_ckpt = time.monotonic()
        bar = tqdm(total=self.cfg.steps, initial=self.step, desc='local context', leave=False)
        while self.step < self.cfg.steps and not self._stop:
            if max_minutes is not None and time.monotonic() - start > 60 * max_minutes:
                break
            t0 = time.perf_counter()
            row = self.train_step()
            dt = time.perf_counter() - t0
            self.elapsed_s += dt
            self.step += 1
            row.update(step=self.step, lr=self.lr_at(self.step - 1),
                       pairs_per_s=self.cfg.pairs / dt, elapsed_s=round(self.elapsed_s, 1))
            self.log.write(row)
            bar.update(1)
            bar.set_postfix(loss=f"{row['loss']:.3f}", acc=f"{row['match_accuracy']:.2f}",
                            pairs_s=f"{row['pairs_per_s']:.1f}")
            if self.val is not None and (self.step % self.cfg.val_every == 0
                                         or self.step == self.cfg.steps):
                self.last_val = {'step': self.step, **self.validate()}
                self.val_log.write(self.last_val)
                log.info('local context step %d: %s', self.step, self.last_val)
            if time.monotonic() - last_ckpt >= self.checkpoint_every_s:
                self._save()
                last_ckpt = time.monotonic()
        bar.close()
        if self.val is not None and (self.last_val is None or self.last_val['step'] != self.step):
            self.last_val = {'step': self.step, **self.validate()}     # e.g. a finished resume
        self._save()

    def _save(self) -> None:
        save_checkpoint(self.checkpoint_path, self.head, self.optimizer,
                        {'step': self.step, 'elapsed_s': self.elapsed_s}, self.rng)

    def _load(self) -> None:
        ckpt = load_checkpoint(self.checkpoint_path, self.head)
        self.optimizer.load_state_dict(ckpt.optimizer_state)
        self.step = int(ckpt.progress['step'])
        self.elapsed_s = float(ckpt.progress.get('elapsed_s', 0.0))
        self.rng = restore_rng(ckpt)
        log.info('resumed local context training at step %d', self.step)
