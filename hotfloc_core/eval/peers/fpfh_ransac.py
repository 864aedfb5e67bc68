"""open3d FPFH features + RANSAC global registration (the classical registration peer)."""

from __future__ import annotations

import time

import numpy as np

from hotfloc_core.errors import InputError

try:  # open3d is heavy; import lazily in case a caller never uses the peer
    import open3d as o3d
except ImportError:  # pragma: no cover - open3d is in requirements.txt
    o3d = None


def _cloud(points: np.ndarray, voxel_m: float):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.asarray(points, dtype=np.float64).reshape(-1, 3)))
    pcd = pcd.voxel_down_sample(voxel_m)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel_m, max_nn=30))
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_m, max_nn=100))
    return pcd, feat


def fpfh_ransac(source: np.ndarray, target: np.ndarray, voxel_m: float = 0.8,
                max_iterations: int = 100_000, confidence: float = 0.999,
                seed: int = 0) -> tuple[np.ndarray, dict]:
    """Register (N, 3) ``source`` onto (M, 3) ``target`` (metres).

    Returns (T_target_source (4, 4) float64, info {'fitness', 'inlier_rmse', 'correspondences',
    'features_cpu_ms' (voxel grid, normals and FPFH of both clouds), 'ransac_cpu_ms'}) with
    process CPU times (open3d runs both on every core).
    """
    if o3d is None:
        raise InputError('open3d is not installed; the fpfh_ransac peer needs it')
    if len(source) < 10 or len(target) < 10:
        raise InputError('fpfh_ransac needs at least 10 points per cloud')
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)  # no stdout warnings
    o3d.utility.random.seed(int(seed))
    reg = o3d.pipelines.registration
    t0 = time.process_time()
    src, src_f = _cloud(source, voxel_m)
    tgt, tgt_f = _cloud(target, voxel_m)
    t1 = time.process_time()
    dist = 1.5 * voxel_m
    result = reg.registration_ransac_based_on_feature_matching(
        src, tgt, src_f, tgt_f, True, dist,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
         reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(max_iterations, confidence))
    info = {'fitness': float(result.fitness), 'inlier_rmse': float(result.inlier_rmse),
            'correspondences': int(len(result.correspondence_set)),
            'features_cpu_ms': (t1 - t0) * 1e3, 'ransac_cpu_ms': (time.process_time() - t1) * 1e3}
    return np.asarray(result.transformation, dtype=np.float64).copy(), info
