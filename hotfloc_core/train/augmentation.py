"""Training augmentation of body-frame submaps in metric units (paper: jitter, point removal,
translation within +-5 m, yaw within +-180 deg, sector occlusion up to 45 deg).

Every call returns the augmented points and the rigid transform ``T_aug_body`` (4x4 float64) it
applied, so ground truth can be updated: a pair's ``T_cand_query`` becomes
``T_aug_cand @ T_cand_query @ inv(T_aug_query)``.
"""

from __future__ import annotations

import numpy as np

from hotfloc_core.geometry import apply, invert, make_transform, rotation_z


class Augmenter:
    """Random metric augmentation; all randomness comes from the generator given per call."""

    def __init__(self, jitter_sigma_m: float = 0.05, jitter_clip_m: float = 0.15,
                 max_removal_fraction: float = 0.2, translation_m: float = 5.0,
                 translation_z_m: float = 0.5, yaw_deg: float = 180.0,
                 occlusion_prob: float = 0.5, occlusion_min_deg: float = 10.0,
                 occlusion_max_deg: float = 45.0, min_points: int = 64) -> None:
        self.jitter_sigma_m = jitter_sigma_m
        self.jitter_clip_m = jitter_clip_m
        self.max_removal_fraction = max_removal_fraction
        self.translation_m = translation_m
        self.translation_z_m = translation_z_m
        self.yaw_rad = np.radians(yaw_deg)
        self.occlusion_prob = occlusion_prob
        self.occlusion_range_rad = (np.radians(occlusion_min_deg), np.radians(occlusion_max_deg))
        self.min_points = min_points

    @classmethod
    def from_config(cls, cfg) -> Augmenter:
        """From a ``TrainAugmentConfig``."""
        return cls(cfg.jitter_sigma_m, cfg.jitter_clip_m, cfg.max_removal_fraction,
                   cfg.translation_m, cfg.translation_z_m, cfg.yaw_deg, cfg.occlusion_prob,
                   cfg.occlusion_min_deg, cfg.occlusion_max_deg)

    def __call__(self, points: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """points (N, 3) float32 body frame, metres -> (augmented (M, 3) float32, T_aug_body)."""
        pts = occlude_sector(points, rng, self.occlusion_prob, self.occlusion_range_rad,
                             self.min_points)
        pts = remove_random(pts, rng, self.max_removal_fraction, self.min_points)
        pts = jitter(pts, rng, self.jitter_sigma_m, self.jitter_clip_m)
        T = random_rigid(rng, self.yaw_rad, self.translation_m, self.translation_z_m)
        return apply(T, pts).astype(np.float32), T


def occlude_sector(points: np.ndarray, rng: np.random.Generator, prob: float,
                   range_rad: tuple[float, float], min_points: int = 64) -> np.ndarray:
    """With probability ``prob`` drop the points of one random azimuth sector seen from the
    sensor at the body origin (width uniform in ``range_rad``). Keeps >= min_points."""
    if rng.random() >= prob or range_rad[1] <= 0:
        return points
    width = rng.uniform(*range_rad)
    start = rng.uniform(-np.pi, np.pi)
    az = np.arctan2(points[:, 1], points[:, 0])
    rel = np.mod(az - start, 2 * np.pi)
    keep = rel > width
    return points[keep] if keep.sum() >= min_points else points


def remove_random(points: np.ndarray, rng: np.random.Generator, max_fraction: float,
                  min_points: int = 64) -> np.ndarray:
    """Drop a random fraction in [0, max_fraction] of the points (keeps >= min_points)."""
    n = len(points)
    n_keep = max(min(n, min_points), int(round(n * (1.0 - rng.uniform(0, max_fraction)))))
    if n_keep >= n:
        return points
    return points[np.sort(rng.choice(n, n_keep, replace=False))]


def jitter(points: np.ndarray, rng: np.random.Generator, sigma_m: float,
           clip_m: float) -> np.ndarray:
    """Add clipped Gaussian noise (metres) to every coordinate."""
    if sigma_m <= 0:
        return points
    noise = np.clip(rng.normal(0.0, sigma_m, points.shape), -clip_m, clip_m)
    return (points + noise).astype(np.float32)


def random_rigid(rng: np.random.Generator, yaw_rad: float, translation_m: float,
                 translation_z_m: float) -> np.ndarray:
    """T_aug_body: yaw uniform in [-yaw_rad, yaw_rad], xy uniform in +-translation_m, z in
    +-translation_z_m (4x4 float64)."""
    yaw = rng.uniform(-yaw_rad, yaw_rad)
    t = np.array([rng.uniform(-translation_m, translation_m),
                  rng.uniform(-translation_m, translation_m),
                  rng.uniform(-translation_z_m, translation_z_m)])
    return make_transform(rotation_z(yaw), t)


def fold_into_gt(T_cand_query: np.ndarray, T_aug_cand: np.ndarray,
                 T_aug_query: np.ndarray) -> np.ndarray:
    """Ground truth between augmented clouds: T_aug_cand @ T_cand_query @ inv(T_aug_query)."""
    return T_aug_cand @ T_cand_query @ invert(T_aug_query)
