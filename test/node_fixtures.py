"""A small simulated map for node tests, built in code (seeded; no trained weights needed).

Until trained weights exist the map is built from the very submaps the queries come from, with a
seeded untrained network: retrieval then finds the identical entry and the registration of two
identical clouds must recover the identity, so a correct live path lands on the ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hotfloc_core.config import HotflocConfig, load_config
from hotfloc_core.mapping import write_map_from_clouds
from hotfloc_core.model.network import HOTFLoc, save_network
from hotfloc_core.preprocess import Preprocessor
from hotfloc_core.sim.generate import simulate

# Node settings that keep one localisation to seconds on a shared 2-core CPU.
NODE_OVERRIDES = {'reranker': 'none', 'accept': {'max_registrations': 1},
                  'preprocess': {'max_points': 1500}}


@dataclass
class TestMap:
    weights: Path
    map_path: Path
    submaps: list[np.ndarray]  # (N, 3) float32 body frame
    T_map_body: np.ndarray  # (K, 4, 4) float64 ground truth
    stamps_ns: np.ndarray  # (K,) int64


def node_config() -> HotflocConfig:
    return load_config(None, NODE_OVERRIDES)


def write_map(path: Path, net: HOTFLoc, cfg: HotflocConfig, submaps, T_map_body, stamps_ns,
              ) -> Path:
    return write_map_from_clouds(path, net.encode, net.fingerprint(), net.level_dims,
                                 Preprocessor.from_config(cfg.preprocess), submaps, T_map_body,
                                 stamps_ns, 'node test')


def make_test_map(out: Path, num_submaps: int = 4, seed: int = 3) -> TestMap:
    """Simulate ``num_submaps`` tiny-forest submaps, save seeded weights, build the map."""
    cfg = node_config()
    session = simulate('tiny', seed=seed, num_sessions=1, num_submaps=num_submaps,
                       aerial=False).sessions[0]
    torch.manual_seed(seed)
    net = HOTFLoc.from_config(cfg.model).eval()
    weights = out / 'weights.safetensors'
    save_network(net, weights)
    map_path = write_map(out / 'map', net, cfg, session.submaps, session.T_map_body,
                         session.stamps_ns)
    return TestMap(weights, map_path, list(session.submaps), np.asarray(session.T_map_body),
                   np.asarray(session.stamps_ns))


def write_shifted_map(tm: TestMap, path: Path, shift_xyz: tuple[float, float, float]) -> Path:
    """The same entries with every pose translated by ``shift_xyz`` metres (a second map)."""
    from hotfloc_core.model.network import load_network

    net = load_network(tm.weights, 'cpu')
    T = tm.T_map_body.copy()
    T[:, :3, 3] += np.asarray(shift_xyz)
    return write_map(path, net, node_config(), tm.submaps, T, tm.stamps_ns)
