"""Re-save a weights file with changed registration inference settings, tensors unchanged.

The registration head's inference hyper-parameters (``model.registration`` keys that no tensor
depends on, e.g. num_correspondences, acceptance_radius_m, hypotheses) live in the weights'
model config. Since session 5 the fingerprint leaves them out
(``hotfloc_core.config.REGISTRATION_INFERENCE_KEYS``), so maps stay valid; the change is
recorded in the metadata (``inference_settings``: a list, newest last).

    .venv/bin/python bench/set_inference_settings.py weights/cpu-small.safetensors \\
        hypotheses=both --note 'bench/registration_selection.py --head hypotheses=both'
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# What a setting meant in files saved before it existed.
ABSENT_MEANT = {'hypotheses': 'full', 'spectral_top': 0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('weights', type=Path)
    ap.add_argument('settings', nargs='+', metavar='KEY=VALUE')
    ap.add_argument('--out', type=Path, default=None, help='default: overwrite WEIGHTS')
    ap.add_argument('--note', default='', help='how the new values were chosen')
    args = ap.parse_args(argv)

    from safetensors.torch import load_file

    from hotfloc_core.config import REGISTRATION_INFERENCE_KEYS as INFERENCE_KEYS
    from hotfloc_core.config import model_config_from_dict
    from hotfloc_core.model.network import HOTFLoc, read_metadata, save_network

    meta = read_metadata(args.weights)
    stored = json.loads(meta['model_config'])
    old_cfg = model_config_from_dict(stored)
    reg = stored.setdefault('registration', {})
    changed = {}
    for item in args.settings:
        key, _, value = item.partition('=')
        if key not in INFERENCE_KEYS:
            raise SystemExit(f'{key!r} is not an inference setting ({", ".join(INFERENCE_KEYS)})')
        default = getattr(old_cfg.registration, key)
        before = reg.get(key, f'absent (the code of the time: {ABSENT_MEANT.get(key, "?")})')
        reg[key] = type(default)(value)
        changed[f'registration.{key}'] = [before, reg[key]]
    cfg = model_config_from_dict(stored)
    net = HOTFLoc.from_config(cfg)
    net.load_state_dict(load_file(str(args.weights), device='cpu'), strict=True)
    history = json.loads(meta.get('inference_settings', '[]'))
    history = history if isinstance(history, list) else [history]
    history.append({'changed': changed, 'note': args.note, 'tensors': 'unchanged',
                    'previous_fingerprint': meta.get('fingerprint', '')})
    meta = {k: v for k, v in meta.items() if k not in ('model_config', 'fingerprint')}
    meta['inference_settings'] = json.dumps(history)
    out = args.out or args.weights
    save_network(net, out, meta)
    print(f'{out}: {changed}; fingerprint {net.fingerprint()[:12]} '
          f'(was {history[-1]["previous_fingerprint"][:12]})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
