"""Joint-training ablation (paper Table "Impact of joint training"), CPU-sized.

Every variant fine-tunes the same stage-1 checkpoint for the same number of stage-2 steps with
the same seed and data, then runs the trainer's validation (Recall@1 without re-ranking, after
MSGV, registration success). Variants: PR only; PR + L_rr; PR + L_cm + L_fm; all losses; all
losses with hard (argmax, reference-style) MSGV matching instead of soft matching.

    .venv/bin/python bench/train_ablation.py config/train_cpu_small.yaml \
        runs/cpu-small/stage1_final.safetensors --steps 40 --out runs/ablation
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

VARIANTS = {
    'pr_only': {'lambda_rr': 0.0, 'lambda_cm': 0.0, 'lambda_fm': 0.0},
    'pr_rr': {'lambda_rr': 1.0, 'lambda_cm': 0.0, 'lambda_fm': 0.0},
    'pr_cm_fm': {'lambda_rr': 0.0, 'lambda_cm': 1.0, 'lambda_fm': 1.0},
    'all': {'lambda_rr': 1.0, 'lambda_cm': 1.0, 'lambda_fm': 1.0},
    'all_hard_msgv': {'lambda_rr': 1.0, 'lambda_cm': 1.0, 'lambda_fm': 1.0},
}


def variant_overrides(name: str, steps: int, out: Path) -> dict:
    train = dict(VARIANTS[name])
    train.update(out_dir=str(out / name), stage2={'epochs': 1, 'steps_per_epoch': steps})
    over: dict = {'train': train}
    if name == 'all_hard_msgv':
        over['model'] = {'msgv': {'soft_matching': False}}
    return over


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('config')
    ap.add_argument('stage1_checkpoint')
    ap.add_argument('--steps', type=int, default=40, help='stage-2 steps per variant')
    ap.add_argument('--out', default='runs/ablation')
    ap.add_argument('--variants', default=','.join(VARIANTS))
    args = ap.parse_args(argv)

    from hotfloc_core.config import load_config
    from hotfloc_core.train.trainer import Trainer

    out = Path(args.out)
    rows = []
    for name in args.variants.split(','):
        cfg = load_config(args.config, variant_overrides(name, args.steps, out))
        tr = Trainer(cfg, out / name)
        tr.start_from(args.stage1_checkpoint, stage=2)
        tr.fit()
        m = tr.progress.best.get('2', {}).get('metrics') or tr.run_validation() or {}
        rows.append((name, m))
        (out / 'ablation.json').write_text(json.dumps(dict(rows), indent=1))
    lines = ['| variant | R@1 (no re-rank) | R@1 MSGV | reg. success |', '|---|---|---|---|']
    for name, m in rows:
        lines.append(f"| {name} | {100 * m.get('recall_at_1', float('nan')):.1f} | "
                     f"{100 * m.get('recall_at_1_msgv', float('nan')):.1f} | "
                     f"{100 * m.get('reg_success', float('nan')):.1f} |")
    table = '\n'.join(lines)
    (out / 'ablation.md').write_text(f'{args.steps} stage-2 steps per variant\n\n{table}\n')
    print(table)
    return 0


if __name__ == '__main__':
    sys.exit(main())
