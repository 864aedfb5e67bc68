"""Data contracts shared by every stage of the pipeline.

Conventions: points are metres, float32, in the frame named by the field. Poses are 4x4 float64
homogeneous matrices named ``T_target_source`` (maps source-frame points into the target frame).
Covariances are 6x6 float64, row-major over (x, y, z, rot x, rot y, rot z).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class Submap:
    """One LiDAR submap.

    points: (N, 3) float32, metres, in the submap's own body frame ``frame_id``.
    stamp_ns: acquisition stamp, integer nanoseconds.
    """

    points: np.ndarray
    stamp_ns: int = 0
    frame_id: str = 'base_link'


@dataclass
class LevelFeatures:
    """Local features of one pyramid level (one or several clouds concatenated).

    xyz: (K, 3) float32, metres, octant centroids in the cloud's body frame.
    feats: (K, d) float32 local features.
    parent: (K,) int64 index of each octant's parent in the next coarser level (same batch
        layout); -1 at the coarsest level.
    batch: (K,) int64 index of the cloud each octant belongs to (0 for a single cloud).
    """

    xyz: torch.Tensor
    feats: torch.Tensor
    parent: torch.Tensor
    batch: torch.Tensor

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def to(self, device: str | torch.device) -> LevelFeatures:
        return LevelFeatures(
            self.xyz.to(device), self.feats.to(device), self.parent.to(device),
            self.batch.to(device),
        )


@dataclass
class Encoding:
    """Backbone output for a batch of B clouds.

    levels: S LevelFeatures ordered fine -> coarse (levels[0] finest, levels[-1] coarsest).
    global_desc: (B, D) float32, L2-normalised global descriptors (D = 256 by default).
    polar_maps: (B, C_a, R_a, S_a) float32 polar-branch feature maps (rings x sectors around
        the sensor, sector 0 at azimuth -pi) for the yaw-aligned ``polar`` re-ranker; None for
        a model without the polar branch.
    """

    levels: list[LevelFeatures]
    global_desc: torch.Tensor
    polar_maps: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.global_desc.shape[0])

    def cloud(self, b: int) -> list[LevelFeatures]:
        """Levels of cloud ``b`` alone, with parent indices re-based and batch index 0."""
        return split_levels(self.levels, b)


def split_levels(levels: list[LevelFeatures], b: int) -> list[LevelFeatures]:
    """Extract cloud ``b`` from batched levels; parent indices are re-based to the cloud."""
    masks = [lv.batch == b for lv in levels]
    # Position of each selected octant inside its own cloud, per level.
    local_index = []
    for lv, m in zip(levels, masks):
        idx = torch.full((len(lv),), -1, dtype=torch.long, device=lv.xyz.device)
        idx[m] = torch.arange(int(m.sum()), device=lv.xyz.device)
        local_index.append(idx)
    out = []
    for s, (lv, m) in enumerate(zip(levels, masks)):
        parent = lv.parent[m]
        if s + 1 < len(levels):
            parent = torch.where(parent >= 0, local_index[s + 1][parent.clamp(min=0)], parent)
        out.append(LevelFeatures(lv.xyz[m], lv.feats[m], parent,
                                 torch.zeros(int(m.sum()), dtype=torch.long,
                                             device=lv.xyz.device)))
    return out


@dataclass
class Candidate:
    """A database entry proposed for a query, in re-ranked order."""

    index: int
    T_map_cand: np.ndarray
    retrieval_score: float
    rerank_score: float | None = None
    stamp_ns: int = 0


@dataclass
class RegistrationResult:
    """Output of the coarse-to-fine registration head for one (candidate, query) pair.

    T_cand_query: (4, 4) float64 maps query body-frame points into the candidate's body frame.
    covariance: (6, 6) float64 of the pose, (x, y, z, rot x, rot y, rot z), candidate frame.
    fitness: share of query fine-level octants with a candidate octant within the head's
        acceptance radius under T_cand_query.
    corr_query, corr_cand: (M, 3) float64 the head's fine correspondence set (query body frame,
        candidate body frame; M = correspondences), or None; lets a refinement recount inliers.
    refined: T_cand_query was refined by ICP (hotfloc_core.model.icp) and the inliers recounted
        under it.
    alternatives: (A, 4, 4) float64 runner-up LGR hypotheses (T_cand_query, best first), or
        None; a refinement may start from them too.
    yaw_flatness: fine overlap after a small turn of the query over the overlap at the pose
        (``model.yaw_flatness``; near 1 = rotation not determined), or None when not computed.
    guided: the coarse matches were restricted to node pairs near each other under a given
        pose (``RegistrationHead.register(guide=...)``): its inliers confirm that pose rather
        than find one, so the localiser accepts it only with independent evidence.
    """

    T_cand_query: np.ndarray
    inlier_count: int
    inlier_ratio: float
    correspondences: int
    fitness: float
    covariance: np.ndarray = field(default_factory=lambda: np.eye(6))
    corr_query: np.ndarray | None = None
    corr_cand: np.ndarray | None = None
    refined: bool = False
    alternatives: np.ndarray | None = None
    yaw_flatness: float | None = None
    guided: bool = False


@dataclass
class LocalisationResult:
    """What ``Localiser.localise`` returns for one submap."""

    stamp_ns: int
    accepted: bool
    T_map_query: np.ndarray | None
    covariance: np.ndarray | None
    candidates: list[Candidate]
    registration: RegistrationResult | None
    matched_index: int | None
    timings_ms: dict[str, float]
    reason: str = ''
    # Not accepted, but the settled attempt is a near miss (>= accept.agree_inliers and every
    # other gate passed): its T_map_query (4, 4) and map-frame covariance (6, 6), which the
    # odometry gate may publish when the odometry from the last published fix confirms it.
    near_miss: tuple[np.ndarray, np.ndarray] | None = None
    # Accepted as a near miss that the odometry prior confirmed during registration
    # (accept.odometry.early_accept), not by accept.min_inliers or an agreeing pair.
    odometry_confirmed: bool = False
    # Work done for this result: {'registrations': registration-head calls, 'icp_runs': ICP
    # refinements} (empty where not counted).
    work: dict[str, int] = field(default_factory=dict)
