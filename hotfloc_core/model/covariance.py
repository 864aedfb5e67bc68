"""6x6 pose covariance of a point-to-point registration from its inlier geometry.

Parameterisation (the ROS PoseWithCovariance one): position error of the source origin and
rotation error, both in target-frame axes. A perturbed pose rotates by dtheta about the
transformed source origin t and shifts by dp, so a transformed source point x = R s + t moves by
``dx = dp - [x - t]_x dtheta``. The Gauss-Newton Hessian is H = sum_i J_i^T J_i with
J_i = [I, -[x_i - t]_x] and the covariance sigma^2 H^-1, sigma^2 the per-coordinate inlier
residual variance. Order (x, y, z, rot x, rot y, rot z); metres^2 and rad^2. Re-expressing it in
another frame only needs blockdiag(R, R).
"""

from __future__ import annotations

import numpy as np

from hotfloc_core.errors import RegistrationError

# Floor on the residual standard deviation (metres): noiseless inliers still give a PD covariance.
MIN_SIGMA_M = 1e-3


def _skew(v: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([
        np.stack([z, -v[:, 2], v[:, 1]], -1),
        np.stack([v[:, 2], z, -v[:, 0]], -1),
        np.stack([-v[:, 1], v[:, 0], z], -1),
    ], axis=1)


def registration_covariance(src: np.ndarray, dst: np.ndarray, T_dst_src: np.ndarray,
                            weights: np.ndarray | None = None) -> np.ndarray:
    """Covariance (6, 6) float64 of ``T_dst_src`` estimated from inlier pairs.

    src, dst: (N, 3) inlier correspondences (metres; src in the source frame, dst in the target
    frame); weights: optional (N,) non-negative. Symmetric positive definite; shrinks with more /
    more spread-out inliers and grows with their residual variance. Raises RegistrationError for
    fewer than 3 pairs.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(src)
    if n < 3:
        raise RegistrationError(f'covariance needs >= 3 inlier correspondences, got {n}')
    w = np.ones(n) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w * (n / max(float(w.sum()), 1e-300))  # keep the sum equal to n (information per pair)
    x = src @ T_dst_src[:3, :3].T + T_dst_src[:3, 3]
    res = x - dst
    dof = max(3 * n - 6, 1)
    sigma2 = max(float((w[:, None] * res ** 2).sum()) / dof, MIN_SIGMA_M ** 2)

    lever = x - T_dst_src[:3, 3]
    J = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -_skew(lever)], axis=2)  # (N,3,6)
    H = np.einsum('n,nij,nik->jk', w, J, J)
    H = 0.5 * (H + H.T)
    H += np.eye(6) * (1e-9 * max(np.trace(H), 1e-12))  # keeps degenerate geometry invertible
    cov = sigma2 * np.linalg.inv(H)
    return 0.5 * (cov + cov.T)
