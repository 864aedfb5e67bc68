"""The polar descriptor stage of `hotfloc train` (``train.polar.steps`` > 0).

Trains only ``net.polar`` (model/polar.py) on cached BEV images (train/polar_data.py): each step
draws ``worlds_per_batch`` worlds and ``anchors_per_world`` anchors in each, every anchor with
one positive (<= ``positive_radius_m``, another session when there is one); the loss is a
multi-positive InfoNCE over the whole batch in which pairs farther than ``negative_radius_m``
(or in other worlds) are negatives and pairs in between are ignored. Augmentation is free on a
polar image: a random yaw is a circular shift along sectors, an occlusion a blanked sector span.

Resumable: ``OUT/polar_checkpoint.safetensors`` (polar weights, Adam, RNGs, step; safetensors)
every ``train.checkpoint_every_s``; ``OUT/polar_log.csv`` (every step, with samples/s) and
``OUT/polar_val_log.csv`` (R@1 / R@5 on the validation worlds and on training worlds),
``OUT/polar_curves.png`` (both plotted);
``OUT/polar_final.safetensors`` and ``OUT/polar_best.safetensors`` (inference format).
After the last step MSGV's polar fusion is fitted on ``train.polar.fusion_data`` (worlds the
descriptor did not train on; train/fusion.py) before the final export.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.config_base import to_dict
from hotfloc_core.errors import ConfigError
from hotfloc_core.train.checkpoint import (
    load_checkpoint,
    remap_optimizer_state,
    restore_rng,
    save_checkpoint,
)
from hotfloc_core.train.curves import CsvLog, plot_curves
from hotfloc_core.train.polar_data import BevSet, cross_session_split, cross_source_split

log = logging.getLogger(__name__)

# Metadata of the init file describing the tensors the polar stage keeps unchanged.
INHERITED_METADATA = ('registration_finetune', 'inference_settings', 'local_context_train')


def contrastive_loss(desc: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor,
                     temperature: float) -> torch.Tensor:
    """Multi-positive InfoNCE. desc (B, D) unit rows; pos, neg (B, B) bool (diagonal in
    neither). Each positive pair (i, p) is scored against i's negatives only:
    -log(exp(s_ip / t) / (exp(s_ip / t) + sum_n exp(s_in / t))), averaged over pairs."""
    sim = desc @ desc.T / temperature
    neg_lse = torch.logsumexp(sim.masked_fill(~neg, float('-inf')), dim=1, keepdim=True)
    per_pair = torch.logaddexp(sim, neg_lse) - sim          # -log softmax of the pair
    mask = pos & torch.isfinite(neg_lse)
    if not mask.any():
        return desc.sum() * 0.0
    return per_pair[mask].mean()


def recall(desc_db: torch.Tensor, desc_q: torch.Tensor, dist: np.ndarray, radius_m: float
           ) -> dict[str, float]:
    """Recall@1 / @5 of queries against a database; dist (Q, M) ground-truth metres."""
    k = min(5, desc_db.shape[0])
    top = (desc_q @ desc_db.T).topk(k, dim=1).indices.numpy()
    hit = np.take_along_axis(dist, top, 1) <= radius_m
    return {'recall_at_1': float(hit[:, 0].mean()), 'recall_at_5': float(hit.any(1).mean())}


class PolarTrainer:
    """Owns ``net`` (a HOTFLoc with a polar branch), its BEV data, Adam over ``net.polar``."""

    def __init__(self, cfg, out_dir: str | Path, net, train: BevSet, val: BevSet | None,
                 fusion_data=None, cross_val: BevSet | None = None) -> None:
        if getattr(net, 'polar', None) is None:
            raise ConfigError('train.polar.steps > 0 needs model.polar.enabled: true')
        self.cfg, self.pc, self.tc = cfg, cfg.train.polar, cfg.train
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = torch.device(self.tc.device)
        self.net, self.polar = net.to(self.device), net.polar
        self.train, self.val = train, val
        self.fusion_data = fusion_data      # SubmapSet or None
        self.fusion_result: dict | None = None
        self.last_val: dict | None = None    # the latest validation row (exported with it)
        self.rng = np.random.default_rng(self.tc.seed)
        self.step = 0
        self.elapsed_s = 0.0
        self.best = -1.0
        # anchors and their ground positives are ground submaps; aerial tiles only enter as
        # cross-source positives (``train.polar.cross_source_prob``)
        self.pos_lists = _ground_anchor_neighbours(train, self.pc.positive_radius_m, False)
        self.air_lists = None
        if self.pc.cross_source_prob > 0:
            if not train.is_aerial.any():
                raise ConfigError('train.polar.cross_source_prob > 0 but the training worlds '
                                  'have no aerial tiles (<world>/aerial/)')
            self.air_lists = _ground_anchor_neighbours(train, self.pc.cross_positive_radius_m,
                                                       True)
        self.worlds = [np.flatnonzero((train.world == w) & (np.array(
            [len(p) > 0 for p in self.pos_lists]))) for w in np.unique(train.world)]
        self.worlds = [w for w in self.worlds if len(w)]
        if not self.worlds:
            raise ConfigError(f'train.polar: no training entry has a positive within '
                              f'{self.pc.positive_radius_m} m')
        self.optimizer = torch.optim.AdamW(self.polar.parameters(), lr=self.pc.lr,
                                           weight_decay=self.pc.weight_decay)
        self.log = CsvLog(self.out / 'polar_log.csv')
        self.val_log = CsvLog(self.out / 'polar_val_log.csv')
        self.splits = {}    # name -> (data, database, queries, hit radius m)
        r_val = self.tc.val_radius_m
        if val is not None:
            self.splits['val'] = (val, *cross_session_split(val, r_val), r_val)
        if self.pc.train_val_worlds:
            keep = np.isin(train.world, np.unique(train.world)[:self.pc.train_val_worlds])
            sub = _subset(train, np.flatnonzero(keep))
            try:
                self.splits['train'] = (sub, *cross_session_split(sub, r_val), r_val)
            except Exception as exc:  # single-session worlds: no memorisation check
                log.info('no training-world recall: %s', exc)
        if cross_val is not None:
            r_cross = self.pc.cross_positive_radius_m
            self.splits['cross'] = (cross_val, *cross_source_split(cross_val, r_cross), r_cross)

    @property
    def checkpoint_path(self) -> Path:
        return self.out / 'polar_checkpoint.safetensors'

    # ---------------------------------------------------------------- batches
    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        """Entry indices (B,) with anchors at even and positives at odd positions; (B,) shifts."""
        n_w = min(self.pc.worlds_per_batch, len(self.worlds))
        idx = []
        for w in self.rng.choice(len(self.worlds), n_w, replace=False):
            pool = self.worlds[w]
            for a in self.rng.choice(pool, self.pc.anchors_per_world,
                                     replace=len(pool) < self.pc.anchors_per_world):
                if self.air_lists is not None and len(self.air_lists[a]) and \
                        self.rng.random() < self.pc.cross_source_prob:
                    idx += [int(a), int(self.rng.choice(self.air_lists[a]))]
                    continue
                cands = self.pos_lists[a]
                other = cands[self.train.session[cands] != self.train.session[a]]
                idx += [int(a), int(self.rng.choice(other if len(other) else cands))]
        return np.asarray(idx, np.int64), self.rng.integers(0, self.polar.sectors, len(idx))

    def augment(self, bev: torch.Tensor, shifts: np.ndarray) -> torch.Tensor:
        """Circular sector shifts (a yaw each) and, with occlusion_prob, one blanked span."""
        S = bev.shape[-1]
        cols = (torch.arange(S)[None, :] - torch.from_numpy(shifts)[:, None]) % S   # (B, S)
        out = torch.gather(bev, 3, cols[:, None, None, :].expand_as(bev))
        span = (self.rng.random(len(bev)) < self.pc.occlusion_prob) * \
            self.rng.uniform(0, self.pc.occlusion_max_deg / 360 * S, len(bev))
        start = self.rng.integers(0, S, len(bev))
        rel = (torch.arange(S)[None, :] - torch.from_numpy(start)[:, None]) % S
        keep = (rel >= torch.from_numpy(span)[:, None]).float()                       # (B, S)
        return out * keep[:, None, None, :]

    # ---------------------------------------------------------------- loop
    def lr_at(self, step: int) -> float:
        from hotfloc_core.train.trainer import stage_lr
        return stage_lr(self.pc.lr, step, self.pc.steps, self.pc.warmup_steps,
                        self.pc.lr_milestones, self.pc.lr_gamma)

    def train_step(self) -> dict[str, float]:
        t0 = time.perf_counter()
        lr = self.lr_at(self.step)
        for g in self.optimizer.param_groups:
            g['lr'] = lr
        idx, shifts = self.sample()
        bev = self.augment(self.train.bev[idx].float(), shifts).to(self.device)
        pos, neg, pos_x, neg_x = self.pair_masks(idx)
        self.polar.train()
        desc = self.polar.forward_bev(bev)
        loss = contrastive_loss(desc, pos, neg, self.pc.temperature)
        extra = {}
        if self.air_lists is not None:
            # each ground-aerial positive is scored against the anchor's aerial negatives only
            # (a cross-source map holds tiles alone), and vice versa
            loss_x = contrastive_loss(desc, pos_x, neg_x, self.pc.temperature)
            extra = {'loss_ground': float(loss.detach()), 'loss_cross': float(loss_x.detach())}
            loss = loss + self.pc.cross_weight * loss_x
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.step += 1
        dt = time.perf_counter() - t0
        return {'global_step': self.step, 'loss': float(loss.detach()), 'lr': lr, 'step_s': dt,
                'samples_per_s': len(idx) / dt, **extra}

    def pair_masks(self, idx: np.ndarray) -> tuple[torch.Tensor, ...]:
        """(B, B) bool masks of a batch: ground-ground positives / negatives (positive_radius_m
        / negative_radius_m; other worlds are negatives) and ground-aerial positives /
        negatives (cross_*_radius_m). Aerial-aerial pairs are in none."""
        dist = self.train.distance(idx[:, None], idx[None, :])
        air = self.train.is_aerial[idx]
        ground = ~air[:, None] & ~air[None, :]
        cross = air[:, None] != air[None, :]
        eye = np.eye(len(idx), dtype=bool)
        masks = ((dist <= self.pc.positive_radius_m) & ~eye & ground,
                 (dist > self.pc.negative_radius_m) & ground,
                 (dist <= self.pc.cross_positive_radius_m) & cross,
                 (dist > self.pc.cross_negative_radius_m) & cross)
        return tuple(torch.from_numpy(m).to(self.device) for m in masks)

    @torch.no_grad()
    def descriptors(self, data: BevSet, indices: np.ndarray, chunk: int = 256) -> torch.Tensor:
        self.polar.eval()
        return torch.cat([self.polar.forward_bev(
            data.bev[indices[s:s + chunk]].float().to(self.device)).cpu()
                          for s in range(0, len(indices), chunk)])

    def validate(self) -> dict[str, float]:
        row: dict[str, float] = {'global_step': self.step}
        for name, (data, db, q, radius) in self.splits.items():
            r = recall(self.descriptors(data, db), self.descriptors(data, q),
                       data.distance(q[:, None], db[None, :]), radius)
            row.update({f'{name}_{k}': v for k, v in r.items()})
            row[f'{name}_queries'] = float(len(q))
        return row

    def fit(self, max_minutes: float | None = None, stop=lambda: False) -> None:
        start = time.monotonic()
        last_ckpt = start
        bar = tqdm(total=self.pc.steps, initial=self.step, desc='polar', unit='step')
        while self.step < self.pc.steps:
            t = time.monotonic()
            row = self.train_step()
            self.elapsed_s += time.monotonic() - t
            row['time_s'] = self.elapsed_s
            self.log.write(row)
            bar.update(1)
            bar.set_postfix(loss=f"{row['loss']:.3f}", sps=f"{row['samples_per_s']:.0f}")
            if self.step % self.pc.val_every == 0 or self.step == self.pc.steps:
                self._end_of_block()
                last_ckpt = time.monotonic()
            elif time.monotonic() - last_ckpt > self.tc.checkpoint_every_s:
                self.save()
                last_ckpt = time.monotonic()
            if stop() or (max_minutes is not None and time.monotonic() - start > 60 * max_minutes):
                self.save()
                log.info('polar stage stopped at step %d; checkpoint saved', self.step)
                break
        bar.close()
        if self.step >= self.pc.steps:
            self.fit_fusion()        # the polar branch is unchanged: the last row holds
            self.export(self.out / 'polar_final.safetensors', self.last_val)

    def fit_fusion(self) -> None:
        """Fit MSGV's polar fusion on ``fusion_data`` (no-op without data or fusion)."""
        fusion = getattr(getattr(self.net, 'msgv', None), 'fusion', None)
        if self.fusion_data is None or fusion is None:
            return
        from hotfloc_core.train.fusion import fit_fusion, fusion_lists

        lists = fusion_lists(self.net, self.fusion_data, self.pc.fusion_top_k,
                             self.tc.val_radius_m)
        self.fusion_result = fit_fusion(fusion, lists)
        tqdm.write(f'polar fusion fitted: {self.fusion_result}')

    def _end_of_block(self) -> None:
        row = self.validate()
        row['time_s'] = self.elapsed_s
        self.last_val = row
        self.val_log.write(row)
        log.info('polar step %d: %s', self.step, json.dumps(
            {k: round(v, 3) for k, v in row.items()}))
        tqdm.write('polar validation ' + ', '.join(f'{k} {v:.3f}' for k, v in row.items()))
        plot_curves(self.log.path, self.val_log.path, self.out / 'polar_curves.png',
                    ('loss',), tuple(k for k in row if 'recall' in k))
        score = row.get('val_recall_at_1', -self.step)
        if score > self.best:
            self.best = score
            self.export(self.out / 'polar_best.safetensors', row)
        self.save()

    # ---------------------------------------------------------------- state
    def save(self) -> None:
        save_checkpoint(self.checkpoint_path, self.polar, self.optimizer,
                        {'step': self.step, 'elapsed_s': self.elapsed_s, 'best': self.best},
                        self.rng, to_dict(self.cfg.model),
                        [n for n, _ in self.polar.named_parameters()])

    def resume(self) -> bool:
        if not self.checkpoint_path.is_file():
            return False
        ckpt = load_checkpoint(self.checkpoint_path, self.polar, self.device)
        remap_optimizer_state(self.optimizer, [n for n, _ in self.polar.named_parameters()],
                              ckpt)
        self.rng = restore_rng(ckpt)
        self.step = int(ckpt.progress['step'])
        self.elapsed_s = float(ckpt.progress['elapsed_s'])
        self.best = float(ckpt.progress['best'])
        self.log.truncate_after(self.step)
        self.val_log.truncate_after(self.step)
        log.info('polar stage resumed at step %d', self.step)
        return True

    def export(self, path: Path, metrics: dict | None = None) -> None:
        """Inference-format weights; the init file's records of the parts this stage keeps
        (``INHERITED_METADATA``) are carried over."""
        from hotfloc_core.model.network import read_metadata, save_network
        meta = {}
        if self.pc.init_from:
            meta = {k: v for k, v in read_metadata(self.pc.init_from).items()
                    if k in INHERITED_METADATA}
        meta.update({
            'stage': 'polar', 'global_step': str(self.step), 'train_seed': str(self.tc.seed),
            'val_metrics': json.dumps(metrics or self.validate()),
            'polar_train': json.dumps(to_dict(self.pc)),
            'polar_fusion': json.dumps(self.fusion_result or {})})
        save_network(self.net, path, meta)


def _ground_anchor_neighbours(data: BevSet, radius_m: float, aerial: bool) -> list[np.ndarray]:
    """Per entry, its world's entries within ``radius_m`` that are aerial tiles (``aerial``)
    or ground submaps (not); empty for the tiles themselves (they are never anchors)."""
    air = data.is_aerial
    return [p[air[p] == aerial] if not air[a] else p[:0]
            for a, p in enumerate(data.neighbours(radius_m))]


def _subset(data: BevSet, idx: np.ndarray) -> BevSet:
    return BevSet(data.bev[idx], data.poses[idx], data.world[idx], data.session[idx],
                  data.is_aerial[idx])
