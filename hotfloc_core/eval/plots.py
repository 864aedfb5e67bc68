"""PNG plots of an evaluation: trajectory by error, Recall@N, error CDFs, runtime breakdown,
precision-recall over the acceptance threshold."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hotfloc_core.eval.gates import gate_summary
from hotfloc_core.eval.metrics import per_query, radius_key, recall_curve
from hotfloc_core.eval.peers import PEER_NAMES
from hotfloc_core.eval.runner import EvalRun

STAGES = ('preprocess', 'encode', 'retrieve', 'rerank', 'register')


def _plt():
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    return plt


def write_plots(run: EvalRun, out_dir: str | Path, radii_m: list[float],
                success_rte_m: float = 2.0, success_rre_deg: float = 5.0) -> list[Path]:
    """Write trajectory.png, recall_at_n.png, error_cdf.png, runtime.png and, when a method has
    a confidence, precision_recall.png; return their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    methods = list(run.records)
    pq = {m: per_query(run.records[m], run.db_xy, radii_m, success_rte_m, success_rre_deg)
          for m in methods}
    paths = []

    # 1. Trajectory coloured by translation error, failures marked.
    n = len(methods)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(5 * cols, 4.5 * rows), squeeze=False)
    for ax, m in zip(axes.flat, methods):
        d = pq[m]
        ax.scatter(run.db_xy[:, 0], run.db_xy[:, 1], s=6, c='0.8', label='map entries')
        ev = d.evaluated
        err = np.clip(np.where(np.isfinite(d.rte_m), d.rte_m, 20.0), 0, 20.0)
        sc = ax.scatter(d.gt_xy[ev, 0], d.gt_xy[ev, 1], c=err[ev], cmap='viridis', vmin=0,
                        vmax=20, s=14, label='queries (RTE)')
        fail = ev & ~d.reg_success
        ax.scatter(d.gt_xy[fail, 0], d.gt_xy[fail, 1], marker='x', c='red', s=22,
                   label='registration failure')
        if (~ev).any():
            ax.scatter(d.gt_xy[~ev, 0], d.gt_xy[~ev, 1], marker='+', c='0.5', s=22,
                       label='skipped (no map entry near)')
        ax.set_title(m)
        ax.set_aspect('equal', adjustable='datalim')
        ax.set_xlabel('x (m)')
        ax.set_ylabel('y (m)')
    for ax in list(axes.flat)[n:]:
        ax.axis('off')
    fig.colorbar(sc, ax=axes.ravel().tolist(), label='RTE (m, clipped at 20)')
    axes.flat[0].legend(loc='best', fontsize=7)
    paths.append(out / 'trajectory.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 2. Recall@N curves, one panel per radius.
    fig, axes = plt.subplots(1, len(radii_m), figsize=(4.5 * len(radii_m), 3.8), squeeze=False)
    for ax, r in zip(axes.flat, radii_m):
        for m in methods:
            d = pq[m]
            c = recall_curve(d.top_dist_m[d.evaluated], r)
            ax.plot(np.arange(1, len(c) + 1), 100 * c, marker='.', label=m)
        ax.set_title(f'Recall@N within {radius_key(r)} m')
        ax.set_xlabel('N')
        ax.set_ylabel('recall (%)')
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
    if axes.flat[0].get_legend_handles_labels()[0]:
        axes.flat[0].legend(fontsize=7)
    fig.tight_layout()
    paths.append(out / 'recall_at_n.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 3. Error CDFs (queries without an estimate never reach the curve's top).
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for m in methods:
        d = pq[m]
        for ax, e in zip(axes, (d.rte_m[d.evaluated], d.rre_deg[d.evaluated])):
            if len(e) == 0:
                continue
            s = np.sort(np.maximum(e, 1e-3))   # log axis; inf (no estimate) stays off-plot
            ax.step(s, np.arange(1, len(s) + 1) / len(s) * 100, where='post', label=m)
    for ax, thr, name in zip(axes, (success_rte_m, success_rre_deg), ('RTE (m)', 'RRE (deg)')):
        ax.axvline(thr, color='k', ls='--', lw=0.8)
        ax.set_xscale('log')
        ax.set_xlim(1e-2, 200)
        ax.set_xlabel(name)
        ax.set_ylabel('queries (%)')
        ax.set_ylim(0, 101)
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:
        axes[0].legend(fontsize=7)
    fig.tight_layout()
    paths.append(out / 'error_cdf.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 4. Runtime breakdown (mean ms per stage, stacked).
    fig, ax = plt.subplots(figsize=(8, 0.6 * n + 1.5))
    left = np.zeros(n)
    for stage in STAGES:
        vals = np.array([np.mean([r.timings_ms.get(stage, 0.0) for r in run.records[m]] or [0])
                         for m in methods])
        ax.barh(methods, vals, left=left, label=stage)
        left += vals
    ax.set_xlabel('mean time per query (ms)')
    ax.legend(fontsize=7, ncol=len(STAGES), loc='lower right')
    fig.tight_layout()
    paths.append(out / 'runtime.png')
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    # 5. Precision-recall over the acceptance threshold, operating points marked.
    curves = gate_summary(run.records, run.db_xy, radii_m, PEER_NAMES, run.pair_method,
                          run.gate_thresholds, run.confidence_names, success_rte_m,
                          success_rre_deg)['curves']
    if curves:
        paths.append(write_pr_plot(curves, out / 'precision_recall.png'))
    return paths


def write_pr_plot(curves: dict[str, dict], path: str | Path) -> Path:
    """{method: pr_curve object (hotfloc_core.eval.gates)} -> one PNG, operating points marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for i, (method, c) in enumerate(curves.items()):
        color = f'C{i}'
        keep = [j for j, p in enumerate(c['precision']) if p is not None]
        rec = 100 * np.array([c['recall'][j] for j in keep])
        prec = 100 * np.array([c['precision'][j] for j in keep])
        ax.plot(rec, prec, '.-', color=color, ms=3, lw=1, label=f"{method} ({c['confidence']})")
        op = c.get('operating_point')
        if op and op.get('precision') is not None:
            ax.plot(100 * op['recall'], 100 * op['precision'], marker='*', ms=14, color=color,
                    mec='k', ls='none')
            ax.annotate(f"{op['label']} {op['threshold']:g}", (100 * op['recall'],
                        100 * op['precision']), textcoords='offset points', xytext=(6, -12),
                        fontsize=7)
    ax.set_xlabel('localised: published and right (% of queries)')
    ax.set_ylabel('precision of published poses (%)')
    ax.set_xlim(0, 101)
    ax.set_ylim(0, 101)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc='lower left')
    ax.set_title('precision-recall over the acceptance threshold (star: operating point)')
    fig.tight_layout()
    p = Path(path)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p
