"""The typed config tree of hotfloc (one tree; YAML in config/, ROS parameters generated from it).

Load with ``load_config(path)``; every unknown key at any depth raises ConfigError naming the
dotted path and the nearest valid key. Units are in each field's metadata and error messages.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from hotfloc_core.config_base import from_dict, section, spec, to_dict
from hotfloc_core.errors import ConfigError

# Every re-ranker `make_reranker` builds (rerank/base.py); the CLIs add 'all'.
RERANKER_NAMES = ('msgv', 'sgv', 'polar', 'terrain', 'none')

DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / 'config' / 'default.yaml'


# accept.selection (hotfloc_core.localiser)
POSE_SELECTIONS = ('adaptive', 'most_inliers', 'first_passing')
# model.registration.hypotheses (hotfloc_core.model.lgr.local_to_global): full 6-DoF Kabsch,
# yaw-only (4-DoF), or both per patch.
LGR_HYPOTHESES = ('full', 'yaw', 'both')
# model.registration settings that no tensor and no map entry depends on: they may change
# without retraining or rebuilding a map, so the model fingerprint leaves them out.
REGISTRATION_INFERENCE_KEYS = ('num_correspondences', 'acceptance_radius_m', 'hypotheses',
                               'spectral_top', 'confidence_threshold', 'mutual_topk',
                               'correspondence_threshold', 'refinement_steps',
                               'sinkhorn_iterations', 'patch_mode', 'patch_size',
                               'ground_levelling')


@dataclass
class PreprocessConfig:
    """Cleaning and downsampling of an incoming submap (body frame, metres)."""

    min_range_m: float = spec(0.0, lo=0.0, hi=100.0, unit='m')
    crop_radius_m: float = spec(30.0, lo=1.0, hi=500.0, unit='m')
    voxel_size_m: float = spec(0.4, lo=0.01, hi=10.0, unit='m')
    max_points: int = spec(20000, lo=16, hi=2_000_000, unit='points')
    min_points: int = spec(64, lo=1, hi=100_000, unit='points')
    max_input_points: int = spec(5_000_000, lo=1000, hi=100_000_000, unit='points')


@dataclass
class BackboneConfig:
    """HOTFormerLoc-lite backbone (octree transformer with relay tokens)."""

    coordinates: str = spec('cartesian', choices=('cartesian', 'cylindrical'))
    octree_depth: int = spec(6, lo=3, hi=10)
    stem_down: int = spec(1, lo=0, hi=3)
    channels: list[int] = spec([64, 128, 64], lo=8, hi=1024)
    num_heads: list[int] = spec([4, 8, 4], lo=1, hi=64)
    num_blocks: list[int] = spec([2, 4], lo=1, hi=32)
    patch_size: int = spec(32, lo=4, hi=512, unit='tokens')
    dilation: int = spec(4, lo=1, hi=16)
    mlp_ratio: float = spec(2.0, lo=0.5, hi=8.0)
    drop_path: float = spec(0.1, lo=0.0, hi=0.9)
    cpe_taps: int = spec(7, choices=(7, 27), unit='octree neighbours')

    def validate(self, path: str) -> None:
        if len(self.channels) != len(self.num_heads):
            raise ConfigError(f'{path}.num_heads: needs one entry per channels entry '
                              f'({len(self.channels)}), got {len(self.num_heads)}')
        for c, h in zip(self.channels, self.num_heads):
            if c % h:
                raise ConfigError(f'{path}.num_heads: {h} heads do not divide {c} channels')


@dataclass
class PoolingConfig:
    """Pyramid attention pooling to the global descriptor."""

    pooled_tokens: list[int] = spec([48, 16], lo=1, hi=1024, unit='tokens')
    global_dim: int = spec(256, lo=16, hi=4096)
    mixer_depth: int = spec(4, lo=0, hi=16)


@dataclass
class PolarConfig:
    """Polar bird's-eye-view branch: the yaw-invariant global descriptor (model/polar.py)."""

    enabled: bool = spec(True, doc='global descriptor from the polar branch; false = pyramid '
                                   'attention pooling of the octree features')
    rings: int = spec(32, lo=4, hi=512)
    sectors: int = spec(64, lo=8, hi=1024)
    max_radius_m: float = spec(30.0, lo=1.0, hi=500.0, unit='m')
    channels: list[int] = spec([16, 32, 64, 128], lo=4, hi=1024,
                               doc='CNN stage widths (2x2 max-pool between stages)')
    harmonics: int = spec(2, lo=0, hi=64, doc='azimuth Fourier magnitudes pooled per ring')
    global_dim: int = spec(256, lo=16, hi=4096)
    align_stages: int = spec(2, lo=1, hi=16, doc='CNN stages before the feature map that map '
                                                 'entries store for the polar re-ranker')
    coverage_scale: float = spec(0.75, lo=0.01, hi=10.0,
                                 doc='a sector column counts fully in the aligned comparison '
                                     'from this multiple of the mean points per column')
    coverage_power: float = spec(6.0, lo=0.0, hi=32.0,
                                 doc='exponent of the coverage weight; 0 = every non-empty '
                                     'column counts the same (weights files before 2026-12-25)')


@dataclass
class LocalContextConfig:
    """Learned yaw-invariant keypoint features that SpectralGV matches (model/local_context.py).

    Used by the ``sgv`` re-ranker when the weights have them."""

    enabled: bool = spec(True, doc='false = weights without the head (sgv matches the octree '
                                   'features)')
    radius_m: float = spec(12.0, lo=1.0, hi=100.0, unit='m', doc='horizontal context radius')
    rings: int = spec(8, lo=1, hi=64)
    band_edges_m: list[float] = spec([-4.0, -2.0, -0.5, 0.5, 2.0, 4.0, 8.0], lo=-100.0,
                                     hi=100.0, unit='m',
                                     doc='inner edges of the height bands, relative to the '
                                         'keypoint')
    harmonics: int = spec(3, lo=0, hi=16, doc='azimuthal Fourier magnitudes per cell')
    hidden: int = spec(128, lo=8, hi=4096)
    dim: int = spec(32, lo=4, hi=1024)


@dataclass
class MSGVConfig:
    """Learnable multi-scale geometric verification (levels ordered fine -> coarse).

    CPU-sized defaults; the paper uses num_correspondences [512, 256, 128], feat_dim 128,
    feat_mlp_ratio 2 and all octants (no max_points_per_level cap).
    """

    num_correspondences: list[int] = spec([256, 128, 64], lo=4, hi=4096)
    sigma_d_m: list[float] = spec([5.0, 5.0, 5.0], lo=0.01, hi=100.0, unit='m')
    feat_dim: int = spec(32, lo=8, hi=1024)
    feat_mlp_ratio: float = spec(1.0, lo=0.25, hi=8.0, doc='hidden width / input width')
    power_iterations: int = spec(5, lo=1, hi=100)
    max_points_per_level: int = spec(512, lo=16, hi=100_000, unit='points')
    soft_matching: bool = spec(True, doc='feature-similarity factor in M (trains the MLPs)')
    use_spectral_score: bool = spec(True)
    output_mlp_ratio: float = spec(0.5, lo=0.05, hi=4.0)
    candidate_chunk: int = spec(4, lo=1, hi=1000, unit='candidates')
    polar_fusion: bool = spec(True, doc='the fitness also weighs the yaw-aligned polar map '
                                        'similarity and the retrieval score (learned fusion; '
                                        'needs model.polar)')

    def validate(self, path: str) -> None:
        if len(self.sigma_d_m) != len(self.num_correspondences):
            raise ConfigError(f'{path}.sigma_d_m: needs one entry per num_correspondences entry '
                              f'({len(self.num_correspondences)}), got {len(self.sigma_d_m)}')


@dataclass
class SGVConfig:
    """SpectralGV handcrafted re-ranker.

    level 1 (not the reference's finest level 0): with the CPU point cap, level 0 keeps ~15 % of
    its octants and loses most true partners (docs/performance.md, re-ranking proxy test).
    """

    features: str = spec('auto', choices=('auto', 'local_context', 'octree'),
                         doc='what is matched: the local context head (auto = when the weights '
                             'have it) or the backbone features of the level')
    level: int = spec(1, lo=0, hi=8)
    d_thresh_m: float = spec(1.6, lo=0.01, hi=100.0, unit='m', doc='with octree features')
    local_context_d_thresh_m: float = spec(3.0, lo=0.01, hi=100.0, unit='m',
                                           doc='with local context features')
    max_points: int = spec(512, lo=16, hi=100_000, unit='points')
    power_iterations: int = spec(5, lo=1, hi=100)
    offset_sigma_m: float = spec(3.0, lo=0.0, hi=1000.0, unit='m',
                                 doc="score x exp(-o^2 / 2 sigma^2), o = the distance between "
                                     "the two places implied by the consistent cluster; 0 = "
                                     "the paper's score")
    retrieval_exponent: float = spec(3.0, lo=0.0, hi=100.0,
                                     doc="ranking score = fitness x max(retrieval cosine, 0) ^ "
                                         "this (the descriptor's similarity as a prior; 3 = "
                                         "the best on the fusion worlds, docs/training.md); "
                                         "0 = the fitness alone, as in the paper")


@dataclass
class MSGVInferenceConfig:
    """MSGV re-ranker at inference (the head itself is model.msgv)."""

    geometry: bool = spec(False, doc="compute MSGV's geometric logit for the polar fusion; "
                                     'false = the fusion of the polar similarity and the '
                                     'retrieval score only (the shipped fit weighs the logit '
                                     '-0.12: no top-1 of 655 lists changes without it, ~60 '
                                     'ms less per query; docs/training.md). Networks without '
                                     'the fusion always compute it')


@dataclass
class RegistrationConfig:
    """Coarse-to-fine registration head (GeoTransformer + patches + Sinkhorn + LGR)."""

    hidden_dim: int = spec(64, lo=8, hi=1024)
    num_heads: int = spec(4, lo=1, hi=32)
    blocks: list[str] = spec(['self', 'cross', 'self', 'cross'], choices=None)
    sigma_d_m: float = spec(4.8, lo=0.01, hi=100.0, unit='m')
    sigma_a_deg: float = spec(15.0, lo=0.1, hi=180.0, unit='deg')
    angle_k: int = spec(3, lo=1, hi=16)
    coarse_dim: int = spec(128, lo=8, hi=1024)
    fine_dim: int = spec(64, lo=8, hi=1024)
    num_correspondences: int = spec(256, lo=1, hi=4096)
    patch_mode: str = spec('nearest', choices=('parent', 'nearest'))
    patch_size: int = spec(64, lo=4, hi=1024, unit='points')
    sinkhorn_iterations: int = spec(50, lo=1, hi=500)
    confidence_threshold: float = spec(0.05, lo=0.0, hi=1.0)
    mutual_topk: int = spec(2, lo=1, hi=16)
    acceptance_radius_m: float = spec(2.0, lo=0.01, hi=50.0, unit='m')
    correspondence_threshold: int = spec(3, lo=3, hi=100)
    refinement_steps: int = spec(5, lo=1, hi=50)
    hypotheses: str = spec('both', choices=LGR_HYPOTHESES,
                           doc='LGR patch hypotheses: full 6-DoF Kabsch, yaw-only (4-DoF, for '
                               'roughly gravity-aligned clouds) or both per patch')
    spectral_top: int = spec(50, lo=0, hi=4096, unit='correspondences',
                             doc='LGR also tries Kabsch on the most length-consistent '
                                 'correspondences of the whole set (leading eigenvector of their '
                                 'consistency matrix); 0 = patch hypotheses only')
    ground_levelling: bool = spec(True, doc='LGR refines with the tilt fixed by the ground '
                                  'planes of both clouds (yaw + translation free) when both '
                                  'planes are reliable and the 6-DoF pose disagrees with them '
                                  'by 2-10 deg; false = 6-DoF refinement only')
    fine_level: int = spec(0, lo=0, hi=8)
    matching_radius_m: float = spec(1.6, lo=0.01, hi=50.0, unit='m')
    positive_overlap: float = spec(0.1, lo=0.0, hi=1.0)
    num_gt_patches: int = spec(128, lo=1, hi=4096, unit='patch pairs')


@dataclass
class ModelConfig:
    """The whole network; ``name`` selects the shipped preset (cpu-small or paper)."""

    name: str = spec('cpu-small')
    backbone: BackboneConfig = section(BackboneConfig)
    pooling: PoolingConfig = section(PoolingConfig)
    polar: PolarConfig = section(PolarConfig)
    local_context: LocalContextConfig = section(LocalContextConfig)
    msgv: MSGVConfig = section(MSGVConfig)
    registration: RegistrationConfig = section(RegistrationConfig)


@dataclass
class RetrievalConfig:
    """Global-descriptor search over the map database (faiss inner product)."""

    top_k: int = spec(20, lo=1, hi=1000, unit='candidates')
    index: str = spec('flat', choices=('flat', 'ivf'))
    ivf_threshold: int = spec(100_000, lo=1000, unit='entries')
    ivf_nprobe: int = spec(16, lo=1, hi=4096, unit='lists')


@dataclass
class OdometryGateConfig:
    """Odometry consistency gate of successive fixes (optionally a speed bound without it).

    hotfloc_core/odometry_gate.py; the node reads the ``odom`` topic, evaluate the bag's."""

    enabled: bool = spec(True, doc='hold a fix that the odometry since the last published fix '
                                   'contradicts until the next fix confirms it')
    max_translation_m: float = spec(4.0, lo=0.0, hi=1000.0, unit='m',
                                    doc='allowed distance between a fix and the last published '
                                        'fix carried forward by odometry, before drift')
    max_yaw_deg: float = spec(5.0, lo=0.0, hi=180.0, unit='deg',
                              doc='allowed yaw difference to that prediction, before drift')
    translation_per_m: float = spec(0.05, lo=0.0, hi=10.0, unit='m per m travelled',
                                    doc='odometry drift: tolerance added per metre of odometry '
                                        'path since the reference fix')
    yaw_per_m_deg: float = spec(0.5, lo=0.0, hi=180.0, unit='deg per m travelled',
                                doc='odometry yaw drift: tolerance added per metre travelled '
                                    '(0.1 until 2026-12-24 held right fixes of odometry that '
                                    'drifts ~0.6 deg/m; docs/architecture.md "Odometry gate")')
    yaw_bias: bool = spec(True, doc="estimate the odometry's yaw bias (heading error per metre, "
                                    'e.g. a wheel-odometry or gyro bias) from successive '
                                    'published fixes and take it out of the prediction '
                                    '(odometry_gate.YawBias); off = predict with the raw '
                                    'odometry')
    max_yaw_bias_per_m_deg: float = spec(3.0, lo=0.0, hi=180.0, unit='deg per m travelled',
                                         doc='the yaw bias estimate is clamped to +- this')
    max_gap_s: float = spec(120.0, lo=0.0, hi=86400.0, unit='s',
                            doc='a reference (or held) fix older than this is not trusted: the '
                                'next fix is published unchecked and becomes the reference')
    confirm_first: bool = spec(False, doc='also hold a fix that has no fresh reference to be '
                                          'checked against (the first one, or the first after '
                                          'max_gap_s) until the next fix agrees with it by '
                                          'odometry (or the speed bound): one fix later, an '
                                          'isolated first alias is never published')
    near_miss_m: float = spec(1.0, lo=0.0, hi=100.0, unit='m',
                              doc='a near miss (not accepted, >= accept.agree_inliers, every '
                                  'other gate passed) is published when it lies within this '
                                  '(+ translation_per_m of drift) of the last published fix '
                                  'carried forward by odometry (needs odometry); 0 = never')
    near_miss_deg: float = spec(3.0, lo=0.0, hi=180.0, unit='deg',
                                doc='and within this rotation (all three axes; + '
                                    "yaw_per_m_deg of drift): the last fix's own rotation "
                                    "error and the near miss's add up (2 refused 8 right "
                                    'near misses of 1579 benchmark queries, 3 promotes them '
                                    'and no wrong one; docs/evaluation.md)')
    near_miss_yaw_per_m_deg: float = spec(0.1, lo=0.0, hi=180.0, unit='deg per m travelled',
                                          doc='the near-miss rotation tolerance grows by this '
                                              'per metre travelled (a near miss is weaker '
                                              'evidence than an accepted fix: with '
                                              'yaw_per_m_deg 0.5 a 6.2 deg near miss was '
                                              'published)')
    early_accept: bool = spec(True, doc='during registration, accept the first near miss that '
                                        'the odometry prediction confirms (the near_miss_m / '
                                        'near_miss_deg test) instead of registering more map '
                                        'entries to find a pose with accept.min_inliers or an '
                                        'agreeing pair: fewer registrations per submap, the '
                                        'pose the promotion of a near miss would publish')
    max_speed_mps: float = spec(0.0, lo=0.0, hi=100.0, unit='m/s',
                                doc="without odometry at a fix's stamp: the fix must lie "
                                    'within max_translation_m + this x the seconds since the '
                                    'last published fix (yaw unchecked), else it is held until '
                                    'the next fix confirms it; needs stamps that are capture '
                                    'times (a feed re-stamped faster than it was recorded '
                                    'looks like a fast robot); e.g. 5 for a walking or '
                                    'tracked robot; 0 = no check without odometry')


@dataclass
class AcceptConfig:
    """Gates a registration must pass for the pose to be published."""

    max_registrations: int = spec(5, lo=1, hi=100, unit='candidates',
                                  doc='re-ranked candidates registered per submap '
                                      '(bench/policy.py: 5 localise as many as all 20 at a '
                                      'third of the time)')
    selection: str = spec('adaptive', choices=POSE_SELECTIONS,
                          doc='adaptive: register in re-ranked order, ICP-refine the promising '
                              'attempts, stop at the first that passes; after '
                              'free_registrations attempts go on only while one was promising '
                              '(bench/policy.py); most_inliers: register all max_registrations '
                              'candidates, keep the passing one with most inliers; '
                              'first_passing: refine every attempt, stop at the first passing')
    free_registrations: int = spec(2, lo=1, hi=100, unit='candidates',
                                   doc='adaptive: attempts made before a query without an '
                                       'attempt of continue_inliers is given up')
    promising_inliers: int = spec(40, lo=0, hi=100_000, unit='correspondences',
                                  doc='adaptive: head inliers (before ICP) that make an attempt '
                                      'worth refining (bench/policy.py: below 40 none of 261 '
                                      'validation attempts passed after ICP)')
    continue_inliers: int = spec(40, lo=0, hi=100_000, unit='correspondences',
                                 doc='adaptive: registering goes on past free_registrations '
                                     'only while some attempt reached this many inliers (head '
                                     'or after ICP); 50: 2.10 -> 1.86 registrations per '
                                     'held-out query and ~10 % less time there, but 4 of 1116 '
                                     'benchmark queries less localised (docs/evaluation.md)')
    min_inliers: int = spec(90, lo=3, hi=100_000, unit='correspondences',
                            doc='a registration passes alone with this many inliers; set '
                                'for the shipped head 5b937f04 (it gives right and wrong '
                                'poses more inliers than the previous head, whose gate was '
                                '70; docs/evaluation.md "Registration head")')
    agree_inliers: int = spec(40, lo=0, hi=100_000, unit='correspondences',
                              doc='adaptive: two attempts against different map entries, each '
                                  'with at least this many inliers (and passing the other '
                                  'gates), whose map poses agree within agree_m / agree_deg '
                                  'are accepted (the one with more inliers); 0 = off '
                                  '(bench/policy.py)')
    agree_m: float = spec(1.0, lo=0.0, hi=100.0, unit='m')
    agree_deg: float = spec(2.0, lo=0.0, hi=180.0, unit='deg')
    confirm_neighbour: bool = spec(True, doc='adaptive: after the free_registrations, register '
                                              'next the untried map entry nearest the strongest '
                                              'near miss (agree_inliers, other gates passed), '
                                              'once, so that a neighbour can confirm it '
                                              '(docs/training.md "What we tried")')
    confident_inliers: int = spec(0, lo=0, hi=100_000, unit='correspondences',
                                  doc='most_inliers: stop registering at a passing candidate '
                                      'with at least this many inliers; 0 = register all')
    min_inlier_ratio: float = spec(0.02, lo=0.0, hi=1.0,
                                   doc='inliers / correspondences; correspondences grow with '
                                       'point density, so dense forests (plantations) have '
                                       'right poses at 0.03-0.05 (docs/evaluation.md)')
    min_rerank_score: float = spec(0.0, lo=0.0, hi=1.0)
    max_yaw_flatness: float = spec(0.8, lo=0.0, hi=10.0,
                                   doc='fine overlap (share of query fine octants within '
                                       'flatness_radius_m of a candidate one) after turning the '
                                       'query by +-flatness_yaw_deg about its origin, over the '
                                       'overlap at the pose: a pose whose rotation the clouds do '
                                       'not pin down (the ground rings of a single sweep) is '
                                       'refused above this when it would be accepted '
                                       'alone (agreeing near misses and odometry-confirmed '
                                       'ones are not held to it; bench/foreign_forest.py); '
                                       '0 = off')
    flatness_yaw_deg: float = spec(10.0, lo=0.5, hi=90.0, unit='deg')
    flatness_radius_m: float = spec(0.75, lo=0.05, hi=10.0, unit='m')
    odometry: OdometryGateConfig = section(OdometryGateConfig)


@dataclass
class RefineConfig:
    """ICP refinement of the best registrations on the fine-level octant centroids."""

    candidates: int = spec(3, lo=0, hi=100, unit='registrations',
                           doc='most_inliers: refine the registrations with most inliers, then '
                               'gate and select on the inliers recounted under the refined '
                               'poses (the others are not selected); first_passing / adaptive: '
                               'refine each (adaptive: each promising) '
                               'attempt before its gate; 0 = off')
    radii_m: list[float] = spec([3.0, 2.0, 1.0], lo=0.05, hi=50.0, unit='m',
                                doc='ICP match radius of each stage, coarse to fine')
    iterations: int = spec(10, lo=1, hi=100, doc='ICP steps per radius at most')
    tolerance_m: float = spec(0.02, lo=0.0, hi=1.0, unit='m',
                              doc='a radius stage ends when no point moves more than this')
    hypotheses: int = spec(2, lo=0, hi=8, unit='hypotheses',
                           doc='runner-up LGR hypotheses also refined per registration (the '
                               "most recounted inliers wins); 0 = only the head's pose "
                               '(validation: 2 and 5 localise the same queries, 2 for 15 % '
                               'less time; 0 loses one)')
    screen_points: int = spec(512, lo=0, hi=1_000_000, unit='points',
                              doc='query points of the first ICP stage, which only picks the '
                                  'start among the hypotheses; 0 = all')
    fine_points: int = spec(1024, lo=0, hi=1_000_000, unit='points',
                            doc='query points of the finer ICP stages (evenly spread); 0 = all '
                                '(validation split: same successes at 1024, 19 % less CPU)')
    search_yaw_deg: float = spec(24.0, lo=0.0, hi=180.0, unit='deg',
                                 doc='fine-fitness pose search before ICP (lattice aliases in '
                                     'plantations): yaw offsets up to this about the query '
                                     'origin; 0 with search_xy_m 0 = off')
    search_yaw_step_deg: float = spec(3.0, lo=0.1, hi=90.0, unit='deg', doc='its yaw step')
    search_xy_m: float = spec(4.0, lo=0.0, hi=50.0, unit='m',
                              doc='its horizontal offsets up to this in x and y')
    search_xy_step_m: float = spec(1.0, lo=0.05, hi=10.0, unit='m', doc='its offset step')
    polar_yaw: bool = spec(True, doc='an attempt below accept.min_inliers is also refined from '
                                     "the yaw of the polar maps' alignment (translation 0) and "
                                     'keeps it with more recounted inliers and no lower '
                                     "fitness than the head's pose: where the "
                                     "head's pose is off (sparse sensors), the polar yaw + ICP "
                                     'is often right (networks with the polar branch, ground '
                                     'maps)')
    guided_coverage: float = spec(0.6, lo=0.0, hi=1.0,
                                  doc="partial views: where the share of the query's polar "
                                      'sectors that saw anything is below this (a limited '
                                      'field of view, e.g. a forward-'
                                      'looking solid-state LiDAR against a map of spinning '
                                      'scans), registration restricts the coarse matches to '
                                      'node pairs within guided_radius_m of each other under '
                                      'the polar yaw + ICP pose: every attempt against a '
                                      'full-view map entry, and a failed attempt against a '
                                      'partial one again; such a pose-guided result only counts '
                                      'towards the agreement of two map entries '
                                      '(accept.agree_*) or an odometry-confirmed near miss, '
                                      'never alone; 0 = off (networks with the polar branch)')
    guided_radius_m: float = spec(6.0, lo=0.5, hi=50.0, unit='m',
                                  doc='pose-guided matching: coarse node pairs at most this far '
                                      'apart under the guiding pose')

    def validate(self, path: str) -> None:
        if not self.radii_m:
            raise ConfigError(f'{path}.radii_m: needs at least one radius')


@dataclass
class RuntimeConfig:
    device: str = spec('cpu')
    num_threads: int = spec(1, lo=1, hi=256, unit='threads',
                            doc='torch CPU threads; 1 is the robust choice (docs/performance.md: '
                                '2 threads only pay on an otherwise idle machine with '
                                'OMP_WAIT_POLICY unset)')
    candidate_cache: int = spec(32, lo=0, hi=100_000, unit='map entries',
                                doc='LRU of map entries (features + registration preparation) '
                                    'reused by consecutive queries; 0 = off; ~6 MB per entry')
    precision: str = spec('fp32', choices=('auto', 'fp32', 'bf16'),
                          doc='query encoder arithmetic: fp32, or bf16 autocast (outputs '
                              'float32; 15-24 % faster encodes on an avx512_bf16 CPU, 4 fewer '
                              'of 1579 benchmark queries localised); auto = bf16 on a CPU with '
                              'native bf16 (avx512_bf16 / amx_bf16), else fp32 '
                              '(docs/performance.md "Encoder")')

    def validate(self, path: str) -> None:
        if not (self.device == 'cpu' or self.device.startswith('cuda')
                or self.device == 'mps'):
            raise ConfigError(f"{path}.device: '{self.device}' is not cpu, cuda[:N] or mps")


@dataclass
class BuildConfig:
    """`hotfloc build-map` options."""

    keyframe_spacing_m: float = spec(0.0, lo=0.0, hi=1000.0, unit='m')
    batch_size: int = spec(4, lo=1, hi=256, unit='clouds')
    max_pose_gap_s: float = spec(1.0, lo=0.0, hi=3600.0, unit='s')


@dataclass
class EvalConfig:
    """`hotfloc evaluate` protocol."""

    recall_radii_m: list[float] = spec([3.0, 10.0, 30.0], lo=0.1, hi=1000.0, unit='m')
    success_rte_m: float = spec(2.0, lo=0.01, hi=100.0, unit='m')
    success_rre_deg: float = spec(5.0, lo=0.01, hi=180.0, unit='deg')
    # SR 'succ' counts queries whose top-1 is within this radius (0 = largest recall radius).
    pr_success_radius_m: float = spec(0.0, lo=0.0, hi=1000.0, unit='m')


@dataclass
class NodeConfig:
    """ROS node wiring (only hotfloc_ros reads these)."""

    map_path: str = spec('', doc='map database directory (hotfloc build-map); reload_map '
                         're-reads it')
    weights: str = spec('', doc='network weights (.safetensors); empty = shipped default')
    cloud_topic: str = spec('cloud', doc='PointCloud2 input (submaps, or raw scans)')
    odom_topic: str = spec('odom', doc='nav_msgs/Odometry input (scans mode: required; '
                                       'both modes: the odometry gate accept.odometry)')
    map_frame: str = spec('map', doc='frame_id of the published pose and candidates')
    reliability: str = spec('auto', choices=('auto', 'best_effort', 'reliable'),
                            doc='QoS reliability of the cloud subscription; auto = a best '
                                'effort and a reliable one, each cloud used once (large '
                                'clouds from a reliable publisher arrive only over the '
                                'reliable one; a best-effort publisher matches only the '
                                'other)')
    publish_rate_limit: float = spec(0.0, lo=0.0, hi=1000.0, unit='Hz',
                                     doc='max submaps localised per second (0 = no limit)')
    input_mode: str = spec('submap', choices=('submap', 'scans'),
                           doc='submap: cloud is a body-frame submap; scans: accumulate scans')
    accumulate_distance_m: float = spec(20.0, lo=0.1, hi=1000.0, unit='m',
                                        doc='scans mode: travel per accumulated submap')
    verify_map: bool = spec(True, doc='check every array checksum of the map before using it '
                                      '(at start and on reload_map); false for maps you trust')
    pipelined: bool = spec(False, doc='two worker threads: while one registers a submap, '
                                      'the other encodes and re-ranks the next (2 busy cores: '
                                      '+27 % submaps per second, 2x the latency); false = one '
                                      'worker does all')
    skip_damaged_entries: bool = spec(False, doc='use a damaged map without its damaged entries '
                                                 '(named by the per-entry checksums; checks the '
                                                 'map even with verify_map false); a warning '
                                                 'says how many were dropped')


@dataclass
class TrainAugmentConfig:
    """Training augmentation, metric units, body frame (folded into ground-truth transforms)."""

    jitter_sigma_m: float = spec(0.05, lo=0.0, hi=1.0, unit='m')
    jitter_clip_m: float = spec(0.15, lo=0.0, hi=3.0, unit='m')
    max_removal_fraction: float = spec(0.2, lo=0.0, hi=0.9)
    translation_m: float = spec(5.0, lo=0.0, hi=50.0, unit='m')
    translation_z_m: float = spec(0.5, lo=0.0, hi=10.0, unit='m')
    yaw_deg: float = spec(180.0, lo=0.0, hi=180.0, unit='deg')
    occlusion_prob: float = spec(0.5, lo=0.0, hi=1.0)
    occlusion_min_deg: float = spec(10.0, lo=0.0, hi=180.0, unit='deg')
    occlusion_max_deg: float = spec(45.0, lo=0.0, hi=180.0, unit='deg')


@dataclass
class TrainStageConfig:
    """One training stage: steps are optimiser steps; validation runs after each epoch."""

    epochs: int = spec(10, lo=0, hi=100_000)
    steps_per_epoch: int = spec(50, lo=1, hi=1_000_000, unit='steps')
    batch_pairs: int = spec(8, lo=2, hi=1024, unit='positive pairs')
    lr: float = spec(8e-4, lo=1e-7, hi=1.0)
    warmup_steps: int = spec(20, lo=0, hi=1_000_000, unit='steps')
    lr_milestones: list[float] = spec([0.7], lo=0.0, hi=1.0)
    lr_gamma: float = spec(0.1, lo=1e-4, hi=1.0)


@dataclass
class TrainPolarConfig:
    """Polar descriptor stage (train/polar_trainer.py), first when steps > 0: model.polar only.

    Contrastive on cached BEV images, many worlds per batch."""

    steps: int = spec(0, lo=0, hi=10_000_000, unit='steps', doc='0 = no polar stage')
    init_from: str = spec('', doc='weights file giving every other part of the network '
                                  '(backbone, heads); empty = their fresh initialisation')
    init_polar: bool = spec(False, doc="start the polar branch from init_from's (a "
                                       'fine-tune; needs the same model.polar) instead of '
                                       'a fresh one')
    worlds_per_batch: int = spec(8, lo=1, hi=1024, unit='worlds')
    anchors_per_world: int = spec(16, lo=1, hi=1024, unit='anchors',
                                  doc='each anchor comes with one positive: batch = 2 x worlds '
                                      'x anchors BEV images')
    lr: float = spec(2e-3, lo=1e-7, hi=1.0)
    weight_decay: float = spec(1e-4, lo=0.0, hi=1.0)
    warmup_steps: int = spec(50, lo=0, hi=1_000_000, unit='steps')
    lr_milestones: list[float] = spec([0.6, 0.85], lo=0.0, hi=1.0)
    lr_gamma: float = spec(0.2, lo=1e-4, hi=1.0)
    temperature: float = spec(0.1, lo=1e-3, hi=10.0)
    positive_radius_m: float = spec(3.0, lo=0.1, hi=500.0, unit='m')
    negative_radius_m: float = spec(6.0, lo=0.1, hi=5000.0, unit='m')
    occlusion_prob: float = spec(0.5, lo=0.0, hi=1.0, doc='chance of blanking a sector span')
    occlusion_max_deg: float = spec(60.0, lo=0.0, hi=360.0, unit='deg')
    val_every: int = spec(250, lo=1, hi=1_000_000, unit='steps')
    train_val_worlds: int = spec(4, lo=0, hi=10_000, unit='worlds',
                                 doc='training worlds also scored at validation (memorisation)')
    fusion_data: list[str] = spec([], doc="worlds (not in data) on which MSGV's polar fusion "
                                          'is fitted after the last step; empty = not fitted')
    fusion_top_k: int = spec(20, lo=2, hi=1000, unit='candidates')
    cross_source_prob: float = spec(0.0, lo=0.0, hi=1.0,
                                    doc='share of anchors whose positive is an aerial (ALS) '
                                        "tile of their world; > 0 loads every training "
                                        "world's aerial/ tiles (cross-source training)")
    cross_positive_radius_m: float = spec(30.0, lo=0.1, hi=500.0, unit='m',
                                          doc='ground-aerial pairs this close are positives')
    cross_negative_radius_m: float = spec(50.0, lo=0.1, hi=5000.0, unit='m',
                                          doc='ground-aerial pairs farther are negatives')
    cross_weight: float = spec(1.0, lo=0.0, hi=100.0,
                               doc='weight of the ground-aerial loss beside the ground one')
    cross_val_data: list[str] = spec([], doc='worlds with aerial tiles scored at validation: '
                                             'ground queries against their pooled tiles, hit '
                                             '= within cross_positive_radius_m')


@dataclass
class TrainLocalContextConfig:
    """Local context stage of `hotfloc train` (train/local_context_trainer.py): the head only.

    Runs after the polar stage when steps > 0 and trains model.local_context (SpectralGV's
    keypoint features) on octree centroids (no backbone forward). Keypoints, their cap and
    the validation's threshold are sgv's (sgv.level, sgv.max_points,
    sgv.local_context_d_thresh_m)."""

    steps: int = spec(0, lo=0, hi=10_000_000, unit='steps', doc='0 = no local context stage')
    init_from: str = spec('', doc='weights file giving every other part of the network, when '
                                  'no polar stage ran before this one')
    data: list[str] = spec([], doc='training worlds of this stage; empty = train.data')
    pairs: int = spec(8, lo=1, hi=1024, unit='submap pairs per step')
    pair_radius_m: float = spec(8.0, lo=0.1, hi=500.0, unit='m',
                                doc='submaps this close (world frame) form a pair')
    positive_radius_m: float = spec(1.5, lo=0.01, hi=50.0, unit='m',
                                    doc='keypoints this close in the world frame match')
    negative_radius_m: float = spec(4.0, lo=0.01, hi=500.0, unit='m')
    temperature: float = spec(0.07, lo=1e-3, hi=10.0)
    anchor_keypoints: int = spec(256, lo=8, hi=100_000, unit='keypoints')
    lr: float = spec(2e-3, lo=1e-7, hi=1.0, doc='cosine schedule, 50 warm-up steps')
    val_every: int = spec(200, lo=1, hi=1_000_000, unit='steps')
    val_top_k: int = spec(20, lo=2, hi=1000, unit='candidates',
                          doc="validation lists: the descriptor's top-k on train.val_data")


@dataclass
class TrainRegistrationConfig:
    """Registration head stage of `hotfloc train` (model/registration_finetune.py): head only.

    Runs after the polar and local context stages when steps > 0: pairs of submaps of
    different sessions of one world within pair_radius_m, the query turned by a random yaw and
    shifted up to shift_m (folded into the ground truth), encoded once by the frozen backbone;
    then Adam steps on the head's coarse and fine matching losses. Resumes per stage: a
    finished stage's file is reused, an unfinished one starts again (minutes)."""

    steps: int = spec(0, lo=0, hi=10_000_000, unit='steps', doc='0 = no registration stage')
    init_from: str = spec('', doc='weights file giving every other part of the network, when '
                                  'no earlier stage ran in this command')
    data: list[str] = spec([], doc='training worlds of this stage; empty = train.data')
    pairs: int = spec(1000, lo=1, hi=1_000_000, unit='pairs', doc='cached cross-session pairs')
    pair_radius_m: float = spec(4.0, lo=0.1, hi=500.0, unit='m')
    shift_m: float = spec(3.0, lo=0.0, hi=100.0, unit='m', doc='random query shift per axis')
    lr: float = spec(1e-3, lo=1e-7, hi=1.0, doc='Adam, constant')
    seed: int = spec(0, lo=0, doc="pair draw and order (its own: the shipped head's run used 0)")
    val_data: list[str] = spec([], doc='worlds whose ground-truth nearest pairs are registered '
                                       'before and after (reported); empty = none')
    val_pairs: int = spec(80, lo=1, hi=100_000, unit='pairs')
    new_head: bool = spec(False, doc="replace the start network's registration head by a fresh "
                                     "one of model.registration's shape (seeded by seed) and "
                                     'train that: a smaller or larger head on the same backbone '
                                     '(bench/model_cost.py prices shapes)')


@dataclass
class TrainGenerateConfig:
    """Simulator worlds `hotfloc train` writes first where missing (train/worlds.py)."""

    train_seeds: str = spec('', doc="seed ranges, a string ('1000-1219,1300'; quote a single "
                                    "seed: '7') of the worlds written into the first "
                                    "train.data folder as <preset>_<seed>; '' = none")
    fusion_seeds: str = spec('', doc='likewise, into the first train.polar.fusion_data folder')
    val_worlds: bool = spec(False, doc='also write every missing train.val_data folder named '
                                       '<preset>_<seed> (e.g. data/train/val/mixed_2000)')
    preset: str = spec('mixed', doc='simulator preset of the seeded worlds (hotfloc_core.sim)')
    sessions: int = spec(2, lo=1, hi=50, unit='sessions per world')
    submaps: int = spec(50, lo=2, hi=100_000, unit='submaps per session')


@dataclass
class TrainConfig:
    """`hotfloc train`: data, two-stage schedule (stage 1 PR only, stage 2 joint), losses."""

    data: list[str] = spec([])
    val_data: list[str] = spec([])
    cache_dir: str = spec('cache/train')
    out_dir: str = spec('runs/train')
    seed: int = spec(0, lo=0)
    device: str = spec('cpu')
    num_threads: int = spec(2, lo=1, hi=256, unit='threads')
    max_points: int = spec(8192, lo=64, hi=1_000_000, unit='points')
    positive_radius_m: float = spec(5.0, lo=0.1, hi=500.0, unit='m')
    negative_radius_m: float = spec(20.0, lo=0.1, hi=5000.0, unit='m')
    registration_radius_m: float = spec(6.0, lo=0.1, hi=500.0, unit='m')
    hard_negative_batches: bool = spec(False, doc='anchors of a world packed just beyond '
                                              'negative_radius_m (hardest negatives)')
    freeze: list[str] = spec([], doc='parameter name prefixes kept fixed (e.g. '
                                     'backbone.stem): no gradient, not in the optimiser')
    overlap_radius_m: float = spec(1.6, lo=0.01, hi=50.0, unit='m')
    tsap_tau: float = spec(0.01, lo=1e-5, hi=10.0)
    positives_per_query: int = spec(4, lo=1, hi=1024)
    triplet_margin: float = spec(0.2, lo=0.0, hi=2.0)
    stage2_pr_loss: str = spec('triplet', choices=('triplet', 'tsap'))
    rerank_triplets: int = spec(4, lo=0, hi=1024, unit='anchors')
    registration_pairs: int = spec(2, lo=0, hi=1024, unit='pairs')
    lambda_rr: float = spec(1.0, lo=0.0, hi=100.0)
    lambda_cm: float = spec(1.0, lo=0.0, hi=100.0)
    lambda_fm: float = spec(1.0, lo=0.0, hi=100.0)
    weight_decay: float = spec(1e-4, lo=0.0, hi=1.0)
    checkpoint_every_s: float = spec(180.0, lo=1.0, hi=86400.0, unit='s')
    val_queries: int = spec(48, lo=1, hi=100_000, unit='submaps')
    val_registrations: int = spec(16, lo=0, hi=100_000, unit='pairs')
    val_top_k: int = spec(10, lo=1, hi=100, unit='candidates')
    val_radius_m: float = spec(3.0, lo=0.1, hi=500.0, unit='m')
    stage1: TrainStageConfig = section(TrainStageConfig)
    stage2: TrainStageConfig = section(TrainStageConfig)
    augment: TrainAugmentConfig = section(TrainAugmentConfig)
    polar: TrainPolarConfig = section(TrainPolarConfig)
    local_context: TrainLocalContextConfig = section(TrainLocalContextConfig)
    registration: TrainRegistrationConfig = section(TrainRegistrationConfig)
    generate: TrainGenerateConfig = section(TrainGenerateConfig)


@dataclass
class HotflocConfig:
    """Root of the config tree (config/default.yaml)."""

    reranker: str = spec('msgv', choices=RERANKER_NAMES)
    aerial_reranker: str = spec(
        'terrain', choices=(*RERANKER_NAMES, 'same'),
        doc='runs instead of the default reranker on a map of aerial tiles (every entry '
            "axis-aligned with the map); 'same' keeps the default")
    preprocess: PreprocessConfig = section(PreprocessConfig)
    model: ModelConfig = section(ModelConfig)
    sgv: SGVConfig = section(SGVConfig)
    msgv: MSGVInferenceConfig = section(MSGVInferenceConfig)
    retrieval: RetrievalConfig = section(RetrievalConfig)
    accept: AcceptConfig = section(AcceptConfig)
    refine: RefineConfig = section(RefineConfig)
    runtime: RuntimeConfig = section(RuntimeConfig)
    build: BuildConfig = section(BuildConfig)
    eval: EvalConfig = section(EvalConfig)
    node: NodeConfig = section(NodeConfig)
    train: TrainConfig = section(TrainConfig)


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> HotflocConfig:
    """Load the YAML config tree (default: config/default.yaml) and apply nested overrides."""
    data: dict[str, Any] = {}
    p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
    if path is not None or p.exists():
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except FileNotFoundError as exc:
            raise ConfigError(f'{p}: config file not found') from exc
        except yaml.YAMLError as exc:
            raise ConfigError(f'{p}: invalid YAML: {exc}') from exc
    if overrides:
        data = _merge(data, overrides)
    return from_dict(HotflocConfig, data)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


def dump_config(cfg: HotflocConfig) -> str:
    """YAML text of a config tree (round-trips through load_config)."""
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def model_config_from_dict(data: dict) -> ModelConfig:
    """ModelConfig from a dict (e.g. the metadata stored with weights)."""
    return from_dict(ModelConfig, data, 'model')


def dump_commented(cfg: HotflocConfig) -> str:
    """YAML of the config tree with a comment per key giving its unit, range and choices."""
    import dataclasses

    lines = ['# hotfloc default configuration (generated by `hotfloc info --dump-config`).',
             '# Every key is optional; unknown keys are errors. Units are in the comments.']

    def walk(obj: Any, indent: int) -> None:
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            pad = '  ' * indent
            if dataclasses.is_dataclass(value):
                doc = (type(value).__doc__ or '').strip().splitlines()
                lines.append(f'{pad}{f.name}:' + (f'  # {doc[0]}' if doc else ''))
                walk(value, indent + 1)
                continue
            meta = f.metadata
            notes = []
            if meta.get('unit'):
                notes.append(meta['unit'])
            if meta.get('lo') is not None or meta.get('hi') is not None:
                notes.append(f"range [{meta.get('lo', '')}, {meta.get('hi') or ''}]")
            if meta.get('choices'):
                notes.append('one of ' + '|'.join(map(str, meta['choices'])))
            text = yaml.safe_dump({f.name: value}, default_flow_style=True).strip()[1:-1]
            lines.append(f'{pad}{text}' + (f"  # {', '.join(notes)}" if notes else ''))

    walk(cfg, 0)
    return '\n'.join(lines) + '\n'
