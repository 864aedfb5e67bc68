"""Test helper: a small map built by a seeded random network (real encoder, real writer)."""

from __future__ import annotations

from pathlib import Path

import torch
import yaml

from hotfloc_core.config import HotflocConfig, load_config
from hotfloc_core.database_writer import MapDatabaseWriter
from hotfloc_core.model.network import HOTFLoc, save_network
from hotfloc_core.preprocess import Preprocessor


def write_net_map(root: Path, submaps, max_points: int, source: str
                  ) -> tuple[HotflocConfig, Path, Path]:
    """Config ``root/cfg.yaml`` (``max_points``, top-4 retrieval, one registration), a network
    drawn with torch seed 0 saved to ``root/w.safetensors``, and the map ``root/map`` of
    ``submaps`` ((N, 3) float32 body-frame points, (4, 4) T_map_body, stamp ns) under the name
    ``source``. Returns (config, config path, weights path)."""
    cfg_path = root / 'cfg.yaml'
    cfg_path.write_text(yaml.safe_dump({'preprocess': {'max_points': max_points},
                                        'retrieval': {'top_k': 4},
                                        'accept': {'max_registrations': 1}}))
    cfg = load_config(cfg_path)
    torch.manual_seed(0)
    net = HOTFLoc.from_config(cfg.model).eval()
    weights = root / 'w.safetensors'
    save_network(net, weights)
    pre = Preprocessor.from_config(cfg.preprocess)
    with MapDatabaseWriter(root / 'map', net.fingerprint(), net.level_dims, source) as w:
        for points, T, stamp_ns in submaps:
            enc = net.encode([torch.from_numpy(pre(points))])
            polar = None if enc.polar_maps is None else enc.polar_maps[0]
            w.add(enc.cloud(0), enc.global_desc[0], T, stamp_ns, polar)
    return cfg, cfg_path, weights
