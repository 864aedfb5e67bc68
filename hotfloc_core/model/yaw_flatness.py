"""Yaw flatness of a registration: does the pose pin the query's rotation down?

A right pose lines up trunks and stems all around the query, so turning the query about its
own origin by a few degrees moves them off their partners and the fine overlap drops to a
third or less. A wrong pose that passed the inlier gates typically rests on structure that is
symmetric about the sensor (the rings a single sweep draws on the ground, a clearing's edge):
turning it changes nothing. The flatness is the ratio of the overlap after the turn (the worse
of +-yaw) to the overlap at the pose; near 1 means the pose is not determined by the clouds.

Convention as in ``icp``: ``T_cand_query`` maps query points into the candidate frame; points
(N, 3) float64 metres (fine-level octant centroids, body frames).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from hotfloc_core.model.fitness_search import spread

# Query points the flatness is measured on (evenly spaced in stored, i.e. Morton, order): on
# 2048 it refuses and keeps the same attempts as on all ~4-8k fine octants (1024 let 3 more
# wrong poses of 39 through) at half the cost (~3.4 ms per attempt).
FLATNESS_POINTS = 2048


def overlap(query_xyz: np.ndarray, cand_tree: cKDTree, T: np.ndarray, radius_m: float) -> float:
    """Share of query points with a candidate point within ``radius_m`` under ``T``."""
    if len(query_xyz) == 0:
        return 0.0
    moved = query_xyz @ T[:3, :3].T + T[:3, 3]
    d, _ = cand_tree.query(moved, k=1, distance_upper_bound=radius_m)
    return float(np.mean(d < radius_m))


def yaw_flatness(query_xyz: np.ndarray, cand_tree: cKDTree, T_cand_query: np.ndarray,
                 yaw_deg: float, radius_m: float, points: int = FLATNESS_POINTS) -> float:
    """max over +-``yaw_deg`` of overlap(T Rz(yaw)) / overlap(T) (Rz about the query origin's
    z axis), on at most ``points`` query points (0 = all); inf when nothing overlaps at the
    pose."""
    T = np.asarray(T_cand_query, dtype=np.float64)
    pts = spread(np.asarray(query_xyz, dtype=np.float64), points)
    base = overlap(pts, cand_tree, T, radius_m)
    if base <= 0:
        return math.inf
    turned = []
    for sign in (-1.0, 1.0):
        a = math.radians(sign * yaw_deg)
        Rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                       [0.0, 0.0, 1.0]])
        T_turn = T.copy()
        T_turn[:3, :3] = T[:3, :3] @ Rz
        turned.append(overlap(pts, cand_tree, T_turn, radius_m))
    return max(turned) / base
