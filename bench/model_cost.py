"""What smaller network shapes would cost per held-out submap (issue 19 planning): encode, one
cloud's registration-head preparation and one registration, CPU ms on one thread.

Seeded random weights (``torch.manual_seed(0)``): the costs depend on shapes, but the
registration's also on how many matches survive, so its figure is indicative only. Clouds: the
dense ``eucalypt_dense_1`` held-out session of ``bench/heldout.py`` (preprocessed like the
node does: 20k points), every registration against the next submap.

    OMP_NUM_THREADS=1 .venv/bin/python bench/model_cost.py [--clouds 6]
        [--variant NAME:CH1/CH2/CH3:B1/B2:HIDDEN:BLOCKS:CORR ...]

A variant's fields: backbone channels, OctFormer / HOTFormer block counts, registration hidden
dim, registration blocks (``self`` / ``cross`` joined by ``+``), coarse correspondences; the
default set is the shipped shape and two smaller ones.
"""

from __future__ import annotations

import os

os.environ.setdefault('OMP_NUM_THREADS', '1')

import argparse  # noqa: E402
import copy  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'bench'))

from _speed_probe import load_and_probe_text  # noqa: E402

SESSION = REPO / 'bench_out/heldout/worlds/eucalypt_dense_1/bags/session_01'
VARIANTS = ('shipped:64/128/64:2/4:64:self+cross+self+cross:256',
            'small-backbone:32/64/32:1/2:64:self+cross+self+cross:256',
            'small:32/64/32:1/2:32:self+cross:128')


def build(spec: str, cfg):
    """(name, HOTFLoc with seeded random weights) of one ``--variant`` spec."""
    try:
        name, ch, blocks, hidden, reg_blocks, corr = spec.split(':')
        m = copy.deepcopy(cfg.model)
        m.backbone.channels = [int(c) for c in ch.split('/')]
        m.backbone.num_heads = [max(1, c // 16) for c in m.backbone.channels]
        m.backbone.num_blocks = [int(b) for b in blocks.split('/')]
        m.registration.hidden_dim = int(hidden)
        m.registration.blocks = reg_blocks.split('+')
        m.registration.num_correspondences = int(corr)
    except ValueError as exc:
        raise SystemExit(f'--variant {spec!r}: {exc} (see the module doc)') from exc
    from hotfloc_core.model.network import HOTFLoc

    torch.manual_seed(0)
    return name, HOTFLoc.from_config(m).eval()


def cpu_ms(fn, *args, **kwargs) -> float:
    """Process CPU milliseconds of one ``fn(*args, **kwargs)``."""
    t0 = time.process_time()
    fn(*args, **kwargs)
    return (time.process_time() - t0) * 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--clouds', type=int, default=6)
    ap.add_argument('--variant', nargs='*', default=list(VARIANTS))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from hotfloc_core.config import load_config
    from hotfloc_core.io import open_source
    from hotfloc_core.preprocess import Preprocessor

    if not SESSION.exists():
        raise SystemExit(f'{SESSION}: run bench/heldout.py first')
    cfg = load_config(None)
    pre = Preprocessor.from_config(cfg.preprocess)
    clouds = []
    for submap, _ in open_source(str(SESSION)):
        clouds.append(torch.from_numpy(pre(submap.points)))
        if len(clouds) >= args.clouds + 10:
            break
    clouds = clouds[10:]            # past the session's start, off the mapped line
    print(f'{len(clouds)} clouds of {SESSION.parent.parent.name}; {load_and_probe_text()}')
    print('| variant | backbone M params | encode ms | preparation ms | registration ms |')
    print('|---|---|---|---|---|')
    for spec in args.variant:
        name, net = build(spec, cfg)
        head = net.registration
        with torch.inference_mode():
            encs = [net.encode([c]).cloud(0) for c in clouds]
            enc = [cpu_ms(net.encode, [c]) for c in clouds]
            prep = [cpu_ms(head.prepare, e) for e in encs]
            reg = []
            for q, c in zip(encs[:-1], encs[1:]):
                prepared = head.prepare(c)
                head._query_context(q)                  # the query's part, as the localiser
                reg.append(cpu_ms(head.register, q, c, cand_prepared=prepared))
        params = sum(p.numel() for p in net.backbone.parameters()) / 1e6
        print(f'| {name} | {params:.2f} | {np.median(enc):.0f} | {np.median(prep):.0f} | '
              f'{np.median(reg):.0f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
