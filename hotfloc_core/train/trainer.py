"""Two-stage trainer of HOTFLoc (paper's joint training protocol, CPU-sized).

Stage 1: place recognition only, truncated Smooth-AP. Stage 2 (joint, fresh Adam):
L = L_triplet + lambda_rr * BCE(MSGV on hard-mined triplets) + lambda_cm * coarse circle
+ lambda_fm * fine NLL, one backward and one optimiser step per batch. Registration pairs are
the batch's closest positive pairs (their encodings are reused; ground truth includes the
augmentation). Resumable: ``checkpoint.safetensors`` in the run folder holds everything needed
for an identical next step.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from hotfloc_core.config_base import to_dict
from hotfloc_core.errors import ConfigError, HotflocError, ModelError
from hotfloc_core.train import losses
from hotfloc_core.train.augmentation import Augmenter, fold_into_gt
from hotfloc_core.train.checkpoint import (
    load_checkpoint,
    load_matching_state,
    remap_optimizer_state,
    restore_rng,
    save_checkpoint,
)
from hotfloc_core.train.curves import CsvLog, plot_curves
from hotfloc_core.train.datasets import (
    PairBatchSampler,
    SubmapSet,
    cap_points,
    overlap_ratio,
)
from hotfloc_core.train.validation import ValidationSplit, validate

log = logging.getLogger(__name__)


def stage_lr(base_lr: float, step: int, total_steps: int, warmup_steps: int,
             milestones: list[float], gamma: float) -> float:
    """Linear warm-up to ``base_lr`` then step decay by ``gamma`` at each milestone fraction."""
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    decays = sum(step >= m * total_steps for m in milestones)
    return base_lr * warm * gamma ** decays


@dataclass
class Progress:
    """Where training stands (saved in checkpoints). ``step`` counts steps inside ``stage``."""

    stage: int = 1
    step: int = 0
    global_step: int = 0
    elapsed_s: float = 0.0
    best: dict = field(default_factory=dict)     # stage -> {'score', 'global_step'}


class Trainer:
    """Owns the network, optimiser, data, RNGs and logs of one training run folder."""

    def __init__(self, cfg, out_dir: str | Path, net=None, train_data: SubmapSet | None = None,
                 val_data: SubmapSet | None = None) -> None:
        self.cfg = cfg
        self.tc = cfg.train
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.device = self.tc.device
        torch.set_num_threads(self.tc.num_threads)
        torch.manual_seed(self.tc.seed)
        self.rng = np.random.default_rng(self.tc.seed)
        if net is None:
            from hotfloc_core.model.network import HOTFLoc
            net = HOTFLoc.from_config(cfg.model)
        self.net = net.to(self.device)
        self._freeze(self.tc.freeze)
        self.train_data = train_data if train_data is not None else self._load(self.tc.data)
        self.val_data = val_data
        if self.val_data is None and self.tc.val_data:
            self.val_data = self._load(self.tc.val_data)
        self.val_split = None
        if self.val_data is not None:
            self.val_split = ValidationSplit.make(self.val_data, self.tc.val_radius_m,
                                                  self.tc.val_queries, self.tc.seed)
        self.augment = Augmenter.from_config(self.tc.augment)
        self.progress = Progress()
        self._stop_requested = False
        self.optimizer = self._make_optimizer()
        self.sampler = self._make_sampler()
        self.train_log = CsvLog(self.out / 'train_log.csv')
        self.val_log = CsvLog(self.out / 'val_log.csv')
        (self.out / 'config.json').write_text(json.dumps(to_dict(cfg), indent=1))

    # ----------------------------------------------------------------- setup
    def _load(self, paths: list[str]) -> SubmapSet:
        from hotfloc_core.preprocess import Preprocessor
        if not paths:
            raise ConfigError('train.data: no training data paths given')
        return SubmapSet.load(paths, Preprocessor.from_config(self.cfg.preprocess),
                              self.tc.cache_dir)

    def stage_cfg(self, stage: int | None = None):
        return self.tc.stage1 if (stage or self.progress.stage) == 1 else self.tc.stage2

    def _freeze(self, prefixes: list[str]) -> None:
        """requires_grad = False on parameters named by ``prefixes`` (ConfigError if a prefix
        matches nothing): autograd then skips the frozen part's backward entirely."""
        names = [n for n, _ in self.net.named_parameters()]
        for prefix in prefixes:
            hits = [n for n in names if n == prefix or n.startswith(prefix + '.')]
            if not hits:
                raise ConfigError(f"train.freeze: '{prefix}' names no parameter of the model")
            for n in hits:
                self.net.get_parameter(n).requires_grad_(False)

    def _param_groups(self) -> tuple[list[str], list[str]]:
        named = [(n, p) for n, p in self.net.named_parameters() if p.requires_grad]
        return ([n for n, p in named if not _no_decay(n, p)],
                [n for n, p in named if _no_decay(n, p)])

    def optimizer_param_names(self) -> list[str]:
        """Model parameter name of each optimiser parameter index."""
        decay, no_decay = self._param_groups()
        return decay + no_decay

    def _make_optimizer(self) -> torch.optim.Optimizer:
        sc = self.stage_cfg()
        params = dict(self.net.named_parameters())
        decay, no_decay = self._param_groups()
        return torch.optim.Adam(
            [{'params': [params[n] for n in decay], 'weight_decay': self.tc.weight_decay},
             {'params': [params[n] for n in no_decay], 'weight_decay': 0.0}], lr=sc.lr)

    def _make_sampler(self) -> PairBatchSampler:
        sc = self.stage_cfg()
        reg_pairs = self.tc.registration_pairs if self.progress.stage == 2 else 0
        return PairBatchSampler(self.train_data, sc.batch_pairs, self.tc.positive_radius_m,
                                self.tc.negative_radius_m, reg_pairs,
                                self.tc.registration_radius_m, self.tc.hard_negative_batches)

    def total_steps(self, stage: int) -> int:
        sc = self.stage_cfg(stage)
        return sc.epochs * sc.steps_per_epoch

    # ----------------------------------------------------------------- checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.out / 'checkpoint.safetensors'

    def save(self, path: Path | None = None) -> Path:
        path = path or self.checkpoint_path
        save_checkpoint(path, self.net, self.optimizer, vars(self.progress).copy(), self.rng,
                        to_dict(self.cfg.model), self.optimizer_param_names())
        return path

    def start_from(self, path: str | Path, stage: int = 2) -> None:
        """Fine-tune: take the model weights of a training checkpoint or an exported weights
        file (RNG, optimiser and progress start fresh) and begin at ``stage``.
        Tensors whose name or shape no longer match the model keep their initialisation."""
        from hotfloc_core.model.network import load_network, read_metadata

        if 'hotfloc_checkpoint' in read_metadata(Path(path)):
            load_checkpoint(path, self.net, self.device, strict=False)
        else:   # an exported weights file (e.g. weights/cpu-small.safetensors)
            load_matching_state(self.net, load_network(path).state_dict(), path)
        self.progress = Progress(stage=stage)
        self.optimizer = self._make_optimizer()
        self.sampler = self._make_sampler()
        log.info('initialised from %s, starting at stage %d', path, stage)

    def resume(self, path: Path | None = None) -> None:
        """Restore model, optimiser, RNGs and progress from a checkpoint. If the model changed
        since (a head gained or lost tensors), matching tensors and their Adam state are
        restored by name and the rest keep their initialisation (logged)."""
        path = path or self.checkpoint_path
        try:
            ckpt = load_checkpoint(path, self.net, self.device)
        except ModelError as exc:
            log.warning('%s; resuming with a partial load', exc)
            ckpt = load_checkpoint(path, self.net, self.device, strict=False)
        self.progress = Progress(**ckpt.progress)
        self.progress.best = {str(k): v for k, v in self.progress.best.items()}
        self.optimizer = self._make_optimizer()
        restored = remap_optimizer_state(self.optimizer, self.optimizer_param_names(), ckpt)
        log.info('restored the Adam state of %d parameters', restored)
        self.sampler = self._make_sampler()
        self.rng = restore_rng(ckpt)
        self.train_log.truncate_after(self.progress.global_step)
        self.val_log.truncate_after(self.progress.global_step)
        log.info('resumed at stage %d step %d (global %d)', self.progress.stage,
                 self.progress.step, self.progress.global_step)

    # ----------------------------------------------------------------- one step
    def train_step(self) -> dict[str, float]:
        """Sample, augment, encode, compute the stage's losses, one Adam step. Returns the row."""
        p = self.progress
        sc = self.stage_cfg()
        lr = stage_lr(sc.lr, p.step, self.total_steps(p.stage), sc.warmup_steps,
                      sc.lr_milestones, sc.lr_gamma)
        for g in self.optimizer.param_groups:
            g['lr'] = lr
        t0 = time.perf_counter()
        self.net.train()
        batch = self.sampler.sample(self.rng)
        clouds, T_aug = self.augmented_clouds(batch.indices)
        loss, row = self.compute_loss(batch, clouds, T_aug)
        self.optimizer.zero_grad(set_to_none=True)
        if loss.requires_grad:
            loss.backward()
            self.optimizer.step()
        row.update(loss=float(loss.detach()), lr=lr, step_s=time.perf_counter() - t0,
                   points=float(np.mean([len(c) for c in clouds])))
        p.step += 1
        p.global_step += 1
        return row

    def augmented_clouds(self, indices: np.ndarray) -> tuple[list[torch.Tensor], list]:
        """Augmented, capped clouds ((N_i, 3) float32 tensors) and their T_aug_body (4x4)."""
        clouds, T_aug = [], []
        for i in indices:
            pts, T = self.augment(self.train_data.points[i], self.rng)
            clouds.append(torch.from_numpy(cap_points(pts, self.tc.max_points, self.rng))
                          .to(self.device))
            T_aug.append(T)
        return clouds, T_aug

    def compute_loss(self, batch, clouds: list[torch.Tensor],
                     T_aug: list[np.ndarray]) -> tuple[torch.Tensor, dict[str, float]]:
        """Total loss of the current stage on one augmented batch, and its logged parts."""
        pos = torch.from_numpy(batch.pos_mask).to(self.device)
        neg = torch.from_numpy(batch.neg_mask).to(self.device)
        enc = self.net(clouds)                  # forward with autograd (encode() is inference)
        desc = enc.global_desc
        row: dict[str, float] = {}
        if self.progress.stage == 1:
            loss = losses.truncated_smooth_ap(desc, pos, neg, self.tc.tsap_tau,
                                              self.tc.positives_per_query)
            row['loss_pr'] = float(loss.detach())
            return loss, row
        loss_pr, trip = losses.batch_hard_triplet(desc, pos, neg, self.tc.triplet_margin)
        if self.tc.stage2_pr_loss == 'tsap':    # triplets still mined for the MSGV loss
            loss_pr = losses.truncated_smooth_ap(desc, pos, neg, self.tc.tsap_tau,
                                                 self.tc.positives_per_query)
        row['loss_pr'] = float(loss_pr.detach())
        row['triplets'] = len(trip.anchor)
        loss = loss_pr
        levels = [enc.cloud(b) for b in range(enc.batch_size)]
        if self.tc.lambda_rr > 0 and self.tc.rerank_triplets > 0 and len(trip.anchor):
            loss_rr, acc = self._rerank_loss(levels, trip)
            row['loss_rr'], row['rr_acc'] = float(loss_rr.detach()), acc
            loss = loss + self.tc.lambda_rr * loss_rr
        if (self.tc.lambda_cm > 0 or self.tc.lambda_fm > 0) and batch.registration:
            reg, ov = self._registration_loss(levels, batch, clouds, T_aug)
            row['overlap'] = ov
            if reg is not None:
                row['loss_cm'] = float(reg['coarse'].detach())
                row['loss_fm'] = float(reg['fine'].detach())
                loss = loss + self.tc.lambda_cm * reg['coarse'] + self.tc.lambda_fm * reg['fine']
        return loss, row

    def _rerank_loss(self, levels, trip) -> tuple[torch.Tensor, float]:
        sel = losses.select_rerank_triplets(trip, self.tc.rerank_triplets)
        logit_pos, logit_neg = [], []
        for a, po, ne in zip(sel.anchor.tolist(), sel.positive.tolist(), sel.negative.tolist()):
            logit = self.net.msgv.logits(levels[a], [levels[po], levels[ne]])    # (2,)
            logit_pos.append(logit[0])
            logit_neg.append(logit[1])
        lp, ln = torch.stack(logit_pos), torch.stack(logit_neg)
        acc = float((lp > ln).float().mean())
        return losses.rerank_bce_logits(lp, ln), acc

    def _registration_loss(self, levels, batch, clouds, T_aug):
        coarse, fine, overlaps = [], [], []
        for qb, cb in batch.registration:
            q_entry, c_entry = int(batch.indices[qb]), int(batch.indices[cb])
            T_gt = fold_into_gt(self.train_data.T_cand_query(c_entry, q_entry),
                                T_aug[cb], T_aug[qb])
            ov = overlap_ratio(clouds[qb].cpu().numpy(), clouds[cb].cpu().numpy(), T_gt,
                               self.tc.overlap_radius_m)
            overlaps.append(ov)
            if ov < 0.1:
                continue
            try:
                T = torch.as_tensor(T_gt, dtype=torch.float32, device=self.device)
                out = self.net.registration.training_losses(levels[qb], levels[cb], T)
            except HotflocError as exc:
                log.debug('registration loss skipped: %s', exc)
                continue
            coarse.append(out['coarse'])
            fine.append(out['fine'])
        if not coarse:
            return None, float(np.mean(overlaps)) if overlaps else 0.0
        return ({'coarse': torch.stack(coarse).mean(), 'fine': torch.stack(fine).mean()},
                float(np.mean(overlaps)))

    # ----------------------------------------------------------------- loop
    def run_validation(self) -> dict[str, float] | None:
        if self.val_split is None:
            return None
        t0 = time.perf_counter()
        ev = self.cfg.eval
        metrics = validate(self.net, self.val_data, self.val_split, self.device,
                           self.tc.val_top_k, self.tc.val_radius_m, self.tc.val_registrations,
                           ev.success_rte_m, ev.success_rre_deg)
        metrics['val_s'] = time.perf_counter() - t0
        return metrics

    def _score(self, stage: int, m: dict[str, float]) -> float:
        if stage == 1:
            return m['recall_at_1']
        parts = [m['recall_at_1'], m['recall_at_1_msgv'],
                 0.0 if math.isnan(m['reg_success']) else m['reg_success']]
        return float(np.mean(parts))

    def _end_of_epoch(self, epoch: int) -> None:
        p = self.progress
        metrics = self.run_validation()
        if metrics is not None:
            self.val_log.write({'global_step': p.global_step, 'stage': p.stage, 'epoch': epoch,
                                'time_s': p.elapsed_s, **metrics})
            score = self._score(p.stage, metrics)
            best = p.best.get(str(p.stage))
            log.info('stage %d epoch %d: %s', p.stage, epoch,
                     ', '.join(f'{k}={v:.3f}' for k, v in metrics.items()))
            if best is None or score >= best['score']:
                p.best[str(p.stage)] = {'score': score, 'global_step': p.global_step,
                                        'metrics': metrics}
                self.export(self.out / f'best_stage{p.stage}.safetensors', metrics)
        self.save()
        plot_curves(self.train_log.path, self.val_log.path, self.out / 'curves.png')

    def export(self, path: Path, metrics: dict | None = None) -> None:
        """Write the network weights (inference format, ``save_network``) with metadata."""
        from hotfloc_core.model.network import save_network
        meta = {'stage': str(self.progress.stage), 'global_step': str(self.progress.global_step),
                'train_seed': str(self.tc.seed),
                'val_metrics': json.dumps(metrics or {})}
        save_network(self.net, path, meta)

    def fit(self, max_minutes: float | None = None) -> Progress:
        """Train until both stages finish or ``max_minutes`` of wall time pass (then checkpoint;
        ``resume()`` + ``fit()`` continues exactly)."""
        start = time.monotonic()
        last_ckpt = start
        p = self.progress
        while p.stage <= 2:
            sc = self.stage_cfg()
            total = self.total_steps(p.stage)
            bar = tqdm(total=total, initial=p.step, desc=f'stage {p.stage}', unit='step')
            while p.step < total:
                t_step = time.monotonic()
                row = self.train_step()
                p.elapsed_s += time.monotonic() - t_step
                epoch = (p.step - 1) // sc.steps_per_epoch
                self.train_log.write({'global_step': p.global_step, 'stage': p.stage,
                                      'epoch': epoch, 'step': p.step, 'time_s': p.elapsed_s,
                                      **_row_defaults(row)})
                bar.update(1)
                bar.set_postfix(loss=f"{row['loss']:.3f}")
                if p.step % sc.steps_per_epoch == 0:
                    self._end_of_epoch(epoch)
                    last_ckpt = time.monotonic()
                elif time.monotonic() - last_ckpt > self.tc.checkpoint_every_s:
                    self.save()
                    last_ckpt = time.monotonic()
                out_of_time = max_minutes is not None and \
                    time.monotonic() - start > 60 * max_minutes
                if out_of_time or self._stop_requested:
                    self.save()
                    bar.close()
                    log.info('stopping at global step %d (%s); checkpoint saved', p.global_step,
                             'time budget' if out_of_time else 'stop requested')
                    return p
            bar.close()
            if total and p.step % sc.steps_per_epoch:
                self._end_of_epoch(p.step // sc.steps_per_epoch)
            self.save(self.out / f'stage{p.stage}_final.safetensors')
            p.stage += 1
            p.step = 0
            if p.stage <= 2:
                self.optimizer = self._make_optimizer()
                self.sampler = self._make_sampler()
        self.save()
        return p

    def request_stop(self) -> None:
        """Ask ``fit`` to checkpoint and return after the current step (signal-safe)."""
        self._stop_requested = True

    def best_export(self) -> Path | None:
        """Path of the best exported network: stage 2 if it ran, else stage 1."""
        for stage in ('2', '1'):
            path = self.out / f'best_stage{stage}.safetensors'
            if stage in self.progress.best and path.is_file():
                return path
        return None


TRAIN_LOG_COLUMNS = ('loss', 'loss_pr', 'loss_rr', 'loss_cm', 'loss_fm', 'rr_acc', 'triplets',
                     'overlap', 'lr', 'step_s', 'points')


def _row_defaults(row: dict) -> dict:
    return {k: row.get(k, float('nan')) for k in TRAIN_LOG_COLUMNS}


def _no_decay(name: str, param: torch.nn.Parameter) -> bool:
    """No weight decay on biases, norms, relay/cls tokens and relative-position tables."""
    return param.ndim <= 1 or any(t in name for t in ('rpe', 'token', 'dustbin', 'alpha'))
