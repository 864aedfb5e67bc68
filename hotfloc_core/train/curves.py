"""Learning curves: append-only CSV logs and a PNG plot of training loss and validation metrics."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any


class CsvLog:
    """Appends dict rows to a CSV file; a row with new keys widens the header (file rewritten)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.fields: list[str] | None = None
        if self.path.is_file() and self.path.stat().st_size > 0:
            with open(self.path, newline='') as fh:
                self.fields = next(csv.reader(fh), None)

    def write(self, row: dict[str, Any]) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row)
            self.path.parent.mkdir(parents=True, exist_ok=True)
        elif any(k not in self.fields for k in row):   # new columns: rewrite with a wider header
            old = read_csv(self.path)
            self.fields += [k for k in row if k not in self.fields]
            with open(self.path, 'w', newline='') as fh:
                w = csv.DictWriter(fh, fieldnames=self.fields)
                w.writeheader()
                w.writerows(old)
        with open(self.path, 'a', newline='') as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields, extrasaction='ignore')
            if new:
                w.writeheader()
            w.writerow({k: _fmt(row.get(k, '')) for k in self.fields})

    def truncate_after(self, global_step: int) -> None:
        """Drop rows logged after ``global_step`` (used on resume so curves never duplicate)."""
        rows = read_csv(self.path)
        if not rows:
            return
        kept = [r for r in rows if int(float(r['global_step'])) <= global_step]
        with open(self.path, 'w', newline='') as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields)
            w.writeheader()
            w.writerows(kept)


def _fmt(v: Any) -> Any:
    return f'{v:.6g}' if isinstance(v, float) else v


def read_csv(path: str | Path) -> list[dict[str, str]]:
    p = Path(path)
    if not p.is_file():
        return []
    with open(p, newline='') as fh:
        return list(csv.DictReader(fh))


def _col(rows: list[dict[str, str]], key: str) -> list[float]:
    out = []
    for r in rows:
        try:
            out.append(float(r.get(key, '')))
        except ValueError:
            out.append(float('nan'))
    return out


JOINT_LOSS_KEYS = ('loss', 'loss_pr', 'loss_rr', 'loss_cm', 'loss_fm')
JOINT_VAL_KEYS = ('recall_at_1', 'recall_at_1_msgv', 'reg_success', 'reg_success_gt_pairs')


def plot_curves(train_csv: str | Path, val_csv: str | Path, png: str | Path,
                loss_keys: tuple[str, ...] = JOINT_LOSS_KEYS,
                val_keys: tuple[str, ...] = JOINT_VAL_KEYS) -> None:
    """Two panels: per-step losses (moving average) and validation metrics per epoch."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    import numpy as np

    train, val = read_csv(train_csv), read_csv(val_csv)
    fig, (ax_l, ax_v) = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        step = np.asarray(_col(train, 'global_step'))
        for key in loss_keys:
            y = np.asarray(_col(train, key))
            ok = np.isfinite(y)
            if not ok.any():
                continue
            w = max(1, min(25, int(ok.sum()) // 10))
            ys = np.convolve(y[ok], np.ones(w) / w, mode='valid')
            ax_l.plot(step[ok][w - 1:], ys, label=key)
        for r0, r1 in zip(train, train[1:]):
            if r0.get('stage') != r1.get('stage'):
                ax_l.axvline(float(r1['global_step']), color='k', ls=':', lw=1)
        ax_l.set_xlabel('step')
        ax_l.set_ylabel('loss (moving average)')
        ax_l.legend(fontsize=8)
    if val:
        step = _col(val, 'global_step')
        for key in val_keys:
            ax_v.plot(step, _col(val, key), marker='o', label=key)
        ax_v.set_ylim(-0.02, 1.02)
        ax_v.set_xlabel('step')
        ax_v.set_ylabel('validation')
        ax_v.legend(fontsize=8)
    fig.tight_layout()
    Path(png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
