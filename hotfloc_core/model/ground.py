"""Ground plane of one cloud's fine octants: the tilt prior of the registration's refinement.

The registration head's rotation error is almost all tilt (roll / pitch): on the 60 forest
pairs of ``bench/register.py`` the median error is 2.4 deg of tilt against 0.3 deg of yaw,
because the fine correspondences are ~2 m octant centroids whose heights shift with the
viewpoint and the season (canopy). The ground under both clouds is one surface, and its normal
in each body frame is measured to ~0.7 deg (median; p90 1.8 deg) from the lowest octant of
every 2 m column. ``lgr.local_to_global`` then refines with the tilt fixed by the two normals
and only yaw + translation free (docs/performance.md "Registration").

Frames: points are one cloud's body frame (metres); a normal is a unit (3,) float64 vector in
that frame pointing up (+z side).
"""

from __future__ import annotations

import numpy as np
import torch

from hotfloc_core.geometry import axis_angle_to_matrix

# Columns (lowest octant per square xy cell) a plane needs to be trusted.
MIN_CELLS = 20
# Robust spread (1.4826 x median absolute residual) of the columns about the plane, at most:
# forest columns of ~2 m octants spread 0.2-0.8 m (median 0.37) about their plane and still
# give normals within ~1 deg; above this the lowest octants are not one surface.
MAX_SPREAD_M = 1.5
# Normals tilted further than this from the body's z axis are refused (not a ground plane).
MAX_TILT_DEG = 30.0
# Cauchy-weighted least-squares iterations of the plane fit.
IRLS_STEPS = 10


def ground_normal(xyz: torch.Tensor | np.ndarray, cell_m: float = 2.0, radius_m: float = 20.0
                  ) -> np.ndarray | None:
    """Up-pointing unit normal (3,) float64 of the ground plane under a cloud, or None.

    xyz: (N, 3) body-frame points (metres; octant centroids or points). The lowest point of
    every ``cell_m`` xy column within ``radius_m`` of the body origin is a ground sample; a
    plane z = a x + b y + c is fitted with Cauchy-weighted least squares (robust to columns
    whose lowest point is a branch, a rock or a car). None when fewer than MIN_CELLS columns,
    a robust spread above MAX_SPREAD_M or a tilt above MAX_TILT_DEG make the plane unreliable.
    """
    pts = xyz.detach().cpu().numpy() if isinstance(xyz, torch.Tensor) else np.asarray(xyz)
    pts = pts.astype(np.float64, copy=False)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        return None
    pts = pts[np.isfinite(pts).all(1) & (np.hypot(pts[:, 0], pts[:, 1]) < radius_m)]
    if len(pts) < MIN_CELLS:
        return None
    cell = np.floor(pts[:, :2] / cell_m).astype(np.int64)
    key = (cell[:, 0] << 32) + cell[:, 1]
    order = np.lexsort((pts[:, 2], key))                 # by column, lowest first
    first = np.r_[True, key[order][1:] != key[order][:-1]]
    low = pts[order[first]]                              # (C, 3) lowest point per column
    if len(low) < MIN_CELLS:
        return None
    A = np.c_[low[:, :2] - low[:, :2].mean(0), np.ones(len(low))]
    w = np.ones(len(low))
    for _ in range(IRLS_STEPS):
        sol = np.linalg.lstsq(A * w[:, None], low[:, 2] * w, rcond=None)[0]
        res = low[:, 2] - A @ sol
        scale = max(1.4826 * float(np.median(np.abs(res))), 0.05)
        w = 1.0 / (1.0 + (res / (2.0 * scale)) ** 2)
    spread = 1.4826 * float(np.median(np.abs(res)))
    n = np.array([-sol[0], -sol[1], 1.0])
    n /= np.linalg.norm(n)
    if spread > MAX_SPREAD_M or np.degrees(np.arccos(n[2])) > MAX_TILT_DEG:
        return None
    return n


def levelling_rotation(normal: np.ndarray) -> np.ndarray:
    """(3, 3) float64 rotation A with A @ normal = +z, the smallest such (no turn about z)."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    v = np.cross(n, [0.0, 0.0, 1.0])                     # axis * sin(angle)
    s, c = float(np.linalg.norm(v)), float(n[2])
    if s < 1e-12:                                        # already up, or upside down
        return np.eye(3) if c > 0 else axis_angle_to_matrix(np.array([np.pi, 0.0, 0.0]))
    return axis_angle_to_matrix(v / s * np.arctan2(s, c))
