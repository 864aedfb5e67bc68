"""Point-to-point ICP on fine-level octant centroids: refines a registration head's pose.

The head's pose comes from ~2 m octants matched by learned features; its rotation is often a
few degrees off (the hypotheses come from single patches, the refinement from a 2 m inlier
radius). ICP over the same centroids, with a shrinking match radius, pulls such near misses in
(docs/evaluation.md "ICP refinement"): it needs no features, only the octant centroids that the
map database already stores.

Convention as in ``lgr``: ``src`` = query body-frame points, ``dst`` = candidate body-frame
points, transforms are ``T_dst_src`` (4x4 float64) with ``dst ~= R @ src + t``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from hotfloc_core.errors import InputError
from hotfloc_core.geometry import apply
from hotfloc_core.model.covariance import registration_covariance
from hotfloc_core.model.fitness_search import (
    SWITCH_RATIO,
    FitnessSearch,
    OccupancyGrid,
    search_grid,
    search_pose,
    spread,
)
from hotfloc_core.types import RegistrationResult

# Covariance of a registration without usable inliers (as the head's, metres^2 / rad^2).
FAILED_COVARIANCE = 1e6
# Fewer matched pairs than this stop an ICP stage (the pose is kept as it is).
MIN_PAIRS = 10


@dataclass
class IcpResult:
    """T_dst_src: (4, 4) float64 refined transform. iterations: ICP steps run.
    pairs: pairs matched by the last step (at its radius, before its update); 0 if none ran."""

    T_dst_src: np.ndarray
    iterations: int
    pairs: int


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(N, 3), (N, 3) paired points (float64, metres) -> (4, 4) T_dst_src, proper rotation.

    The unweighted numpy twin of ``lgr.weighted_kabsch`` (same result to 1e-15): ICP calls it
    once per step, and the torch version costs ~2x per call (116 vs 204 us at 1800 pairs),
    ~+40 % of a refinement with runner-up starts."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    R = Vt.T @ U.T
    if np.linalg.det(R) < 0:          # a reflection: flip the weakest axis
        Vt[2] = -Vt[2]
        R = Vt.T @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def icp_point_to_point(src: np.ndarray, dst: np.ndarray, T_init: np.ndarray,
                       radii_m: tuple[float, ...] = (3.0, 2.0, 1.0), iterations: int = 10,
                       dst_tree: cKDTree | None = None, tol_m: float = 0.02) -> IcpResult:
    """Refine ``T_init`` (4, 4) by point-to-point ICP with a shrinking match radius.

    src: (N, 3) query points; dst: (M, 3) candidate points (metres). For each radius in
    ``radii_m`` run up to ``iterations`` steps (nearest dst point within the radius, Kabsch on
    the pairs); a stage ends early when a step moves the points by less than ``tol_m``, or when
    fewer than MIN_PAIRS pairs are within the radius. ``dst_tree``: a prebuilt cKDTree of dst.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    T = np.asarray(T_init, dtype=np.float64).copy()
    if src.ndim != 2 or src.shape[1] != 3 or dst.ndim != 2 or dst.shape[1] != 3:
        raise InputError(f'icp: expected (N, 3) point sets, got {src.shape} and {dst.shape}')
    if not (np.isfinite(src).all() and np.isfinite(dst).all() and np.isfinite(T).all()):
        raise InputError('icp: non-finite points or initial transform')
    tree = dst_tree if dst_tree is not None else cKDTree(dst)
    steps, pairs = 0, 0
    for radius in radii_m:
        for _ in range(iterations):
            moved = apply(T, src)
            dist, j = tree.query(moved, k=1, distance_upper_bound=radius)
            ok = np.isfinite(dist)
            pairs = int(ok.sum())
            if pairs < MIN_PAIRS:
                break
            a = moved[ok]
            step = _kabsch(a, dst[j[ok]])
            T = step @ T
            steps += 1
            shift = a @ (step[:3, :3] - np.eye(3)).T + step[:3, 3]   # = step(a) - a
            if float(np.einsum('ij,ij->i', shift, shift).max()) < tol_m * tol_m:
                break
    return IcpResult(T, steps, pairs)


def _inlier_mask(T: np.ndarray, src: np.ndarray, dst: np.ndarray, radius_m: float) -> np.ndarray:
    """(M,) bool: correspondence pairs within ``radius_m`` under T_dst_src."""
    return ((apply(T, np.asarray(src, dtype=np.float64)) - dst) ** 2).sum(1) < radius_m ** 2


def refine_registration(reg: RegistrationResult, query_xyz: np.ndarray, cand_xyz: np.ndarray,
                        acceptance_radius_m: float, radii_m: tuple[float, ...] = (3.0, 2.0, 1.0),
                        iterations: int = 10, tol_m: float = 0.02,
                        hypotheses: int = 0, screen_points: int = 0,
                        fine_points: int = 0, search: FitnessSearch | None = None,
                        cand_tree: cKDTree | None = None,
                        grid: OccupancyGrid | None = None) -> RegistrationResult:
    """ICP-refined copy of a head registration, inliers and covariance recounted under it.

    query_xyz / cand_xyz: (N, 3) / (M, 3) fine-level octant centroids (body frames, metres).
    ICP starts from the head's pose and from up to ``hypotheses`` of its runner-up LGR
    hypotheses (``reg.alternatives``); after the first (widest) ICP stage each is re-scored on
    the head's correspondence set (``reg.corr_query`` / ``reg.corr_cand``; inliers = pairs
    within ``acceptance_radius_m``) and only the one with most inliers (ties: the head's pose
    first) runs the finer stages; the result is re-scored the same way. ``screen_points`` > 0:
    that first stage (which only picks the start) runs on at most that many query points,
    evenly spaced in their stored (Morton, i.e. spatially spread) order; ``fine_points`` > 0:
    the finer stages likewise run on at most that many query points. ``search``: the head's
    pose is first replaced by the best pose of a fine-fitness grid around it
    (``fitness_search.search_pose``), and the start that runs the finer stages is the one whose
    screened pose puts most query points on occupied candidate cells, a runner-up only with
    ``fitness_search.SWITCH_RATIO`` times the current best's share (instead of most recounted
    inliers: an alias has as many inliers as the true pose). Covariance
    from the winner's inliers (``registration_covariance``); fitness as the head defines it. A
    failed registration (< 3 inliers) or one without a correspondence set is returned unchanged.
    """
    if reg.inlier_count < 3 or reg.corr_query is None or reg.corr_cand is None:
        return reg
    tree = cand_tree if cand_tree is not None else cKDTree(np.asarray(cand_xyz, np.float64))
    src, dst = reg.corr_query, reg.corr_cand
    if search is None:
        grid = None
    elif grid is None:
        grid = search_grid(cand_xyz, search)
    starts = [reg.T_cand_query]
    if grid is not None:
        starts = [search_pose(reg.T_cand_query, query_xyz, grid, search)[0]]
    if hypotheses > 0 and reg.alternatives is not None:
        starts += list(reg.alternatives[:hypotheses])
    # Every start runs the first (widest) ICP stage; only the best one (most recounted inliers,
    # or the fine fitness with ``search``) runs the finer stages (with one start this is the
    # plain ICP schedule).
    best_T, best_n = None, -1.0
    screen_xyz, fine_xyz = spread(query_xyz, screen_points), spread(query_xyz, fine_points)
    for start in starts:
        T_try = icp_point_to_point(screen_xyz, cand_xyz, start, tuple(radii_m[:1]), iterations,
                                   dst_tree=tree, tol_m=tol_m).T_dst_src
        if grid is None:
            n_try = int(_inlier_mask(T_try, src, dst, acceptance_radius_m).sum())
            better = n_try > best_n
        else:     # a runner-up replaces the first start only on clear fitness evidence
            n_try = float(grid.share(screen_xyz @ T_try[:3, :3].T + T_try[:3, 3]))
            better = best_T is None or n_try >= SWITCH_RATIO * best_n
        if better:
            best_T, best_n = T_try, n_try
    T = icp_point_to_point(fine_xyz, cand_xyz, best_T, tuple(radii_m[1:]), iterations,
                           dst_tree=tree, tol_m=tol_m).T_dst_src
    inl = _inlier_mask(T, src, dst, acceptance_radius_m)
    n_in = int(inl.sum())
    if n_in < 3:
        return dataclasses.replace(reg, T_cand_query=T, inlier_count=n_in,
                                   inlier_ratio=n_in / max(reg.correspondences, 1),
                                   fitness=0.0, covariance=np.eye(6) * FAILED_COVARIANCE,
                                   refined=True)
    dist, _ = tree.query(apply(T, np.asarray(query_xyz, dtype=np.float64)), k=1,
                         distance_upper_bound=acceptance_radius_m)
    return dataclasses.replace(
        reg, T_cand_query=T, inlier_count=n_in, inlier_ratio=n_in / max(reg.correspondences, 1),
        fitness=float(np.isfinite(dist).mean()),
        covariance=registration_covariance(src[inl], dst[inl], T), refined=True)
