"""The mapper's configuration, and its translation to pycolmap's option objects."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Literal, get_args

import pycolmap

#: Ways to treat a focal length from EXIF (``has_prior_focal_length=True``).
ExifFocal = Literal["trust", "soft", "ignore"]
EXIF_FOCAL_MODES: tuple[ExifFocal, ...] = get_args(ExifFocal)

#: Whether the mapping is partitioned into clusters mapped apart and merged.
Partition = Literal["off", "auto", "on"]
PARTITION_MODES: tuple[Partition, ...] = get_args(Partition)

#: Adjustments of up to this many images use a dense solver (pycolmap's default).
_DIRECT_DENSE_MAX_IMAGES = 50


@dataclass(frozen=True)
class MapperConfig:
    """Every knob of the incremental mapper (plain values, so it round-trips through TOML)."""

    # Database
    min_num_matches: int = 15  # image pairs with fewer verified matches are ignored
    # Initial pair
    init_min_num_inliers: int = 100  # two-view inliers an initial pair needs, and 3D points it must keep
    init_max_error: float = 4.0  # pixels
    init_max_forward_motion: float = 0.95
    init_min_tri_angle: float = 16.0  # degrees
    init_max_reg_trials: int = 2
    init_num_relaxations: int = 4  # halve min inliers, then min angle, in turn, this many times
    init_num_trials: int = 50  # initial pairs tried per model before giving up
    init_calibrate_focal: bool = True  # search the initial pair's untrusted focal lengths (third-view score)
    init_focal_search_min_ratio: float = 0.35  # search range, multiples of max(width, height)
    init_focal_search_max_ratio: float = 6.0
    init_focal_search_steps: int = 15
    # Tracks the judging views share with the pair, in all, below which its focal lengths are
    # not searched (too thin to tell candidates apart): they start from the database's.
    init_calibration_min_tracks: int = 200
    init_refine_uncalibrated: bool = True  # the initial adjustment refines a pair left uncalibrated
    # A pair whose homography explains this share of its fundamental matrix's inliers lies on one
    # plane: with two unknown focal lengths (which it cannot fix) used only when no other pair is
    # left, and its focal lengths are searched from the homography.
    init_max_homography_ratio: float = 0.8
    # Registration of the next images
    abs_pose_max_error: float = 8.0  # pixels, RANSAC inlier threshold
    abs_pose_refinement_error_factor: float = 1.0  # P3.5P final refinement on points within this x max error
    abs_pose_min_num_inliers: int = 30
    abs_pose_min_inlier_ratio: float = 0.25
    max_reg_trials: int = 3  # attempts per image and model; retried only after the model changed
    # When no image registers from 2D-3D matches, register one from its 2D-2D matches with the
    # registered images (pycolmap's structure-less resectioning at the database focal, which its
    # pose refinement then refines): on thin databases most matches are not yet triangulated.
    structure_less_fallback: bool = True
    ransac_confidence: float = 0.9999
    ransac_max_iterations: int = 10000
    # Focal length
    exif_focal: ExifFocal = "trust"  # "trust": fixed-focal registration; "soft": P3.5P with a prior; "ignore"
    exif_focal_sigma_ratio: float = 0.1  # relative standard deviation of the EXIF prior in "soft" mode
    min_focal_ratio: float = 0.1  # plausible focal range, multiples of max(width, height)
    max_focal_ratio: float = 10.0
    max_extra_param: float = 1.0  # larger distortion parameters mark a camera as bogus
    # Focal lengths committed on evidence: a P3.5P focal with σ_f / f above this (Gauss-Newton
    # covariance of the pose + focal fit) is weak: held in local BA until a re-estimate is sure.
    focal_weak_sigma_ratio: float = 0.02
    focal_revisit: bool = True  # re-estimate focal lengths (P3.5P on the grown model) before global BA
    focal_revisit_min_change: float = 0.03  # relative change (and > 3 σ) that resets a focal length
    # An image's focal is re-estimated again once its well-seen observations grew by this; 1: always.
    focal_revisit_evidence_ratio: float = 1.1
    # Triangulation
    tri_min_angle: float = 1.5  # degrees
    tri_create_max_angle_error: float = 2.0  # degrees
    tri_continue_max_angle_error: float = 2.0  # degrees
    tri_merge_max_reproj_error: float = 4.0  # pixels
    tri_complete_max_reproj_error: float = 4.0  # pixels
    tri_ignore_two_view_tracks: bool = True
    # Bundle adjustment
    ba_refine_focal_length: bool = True
    ba_refine_principal_point: bool = False
    ba_refine_extra_params: bool = True
    ba_local_num_images: int = 6
    ba_local_max_num_iterations: int = 25
    ba_local_max_refinements: int = 2
    ba_local_max_refinement_change: float = 0.001
    ba_global_images_ratio: float = 1.1  # global BA once the model grew by 10 % ...
    ba_global_points_ratio: float = 1.1
    ba_global_images_freq: int = 500  # ... or by this many images / points
    ba_global_points_freq: int = 250000
    ba_global_max_num_iterations: int = 50
    ba_global_max_refinements: int = 5
    ba_global_max_refinement_change: float = 0.0005
    # A global adjustment while the model grows stops once an iteration lowers the cost by less
    # than this (relative); the one after the last registration runs to convergence (0: always).
    ba_global_growth_function_tolerance: float = 1e-5
    # Adjustments of up to this many images solve the reduced camera system by sparse Cholesky
    # (Ceres' SPARSE_SCHUR), larger ones iteratively (ITERATIVE_SCHUR); COLMAP's default is 1000.
    # On a 1200-image strip the sparse solve took a third of the time per iteration and
    # converged where the iterative one did not (docs/log/partitioned-mapping.md).
    ba_direct_sparse_max_images: int = 2500
    # Intrinsics priors and bounds in every bundle adjustment (mapper.priors)
    ba_priors: bool = True  # false: no priors, bounds or observability rule (stock behaviour)
    ba_distortion_prior_sigma: float = 0.1  # σ of the zero-mean prior on each distortion parameter ...
    # ... or, where more, what moves the image corner by this share of its radius (a long lens's
    # pincushion on a narrow field is a large k1: mapper.priors.distortion_prior_sigmas)
    ba_distortion_corner_sigma: float = 0.02
    ba_distortion_min_radius: float = 0.5  # distortion refined once enough observations lie this far out ...
    ba_distortion_min_observations: int = (
        0  # ... (fraction of the half-diagonal), at least this many; 0: always (measured best)
    )
    # Focal length uncertainty (covariance of the final adjustment)
    focal_uncertainty: bool = True  # σ_f per camera from the final global adjustment
    focal_sigma_flag_ratio: float = 0.02  # images with σ_f / f above this are flagged as poorly determined
    focal_sigma_principal_point: float = 0.01  # σ of the principal point in σ_f (share of max(w, h)); 0: exact
    focal_sigma_tile_images: int = 300  # larger models get σ_f tile by tile, tiles of this many images ...
    focal_sigma_tile_overlap: int = 50  # ... grown by this many images of each neighbouring tile
    # Filtering
    filter_max_reproj_error: float = 4.0  # pixels
    filter_min_tri_angle: float = 1.5  # degrees
    # Models
    multiple_models: bool = True
    max_num_models: int = 50
    min_model_size: int = 3  # smaller models are discarded
    join_models: bool = True  # after mapping, join models that verified matches link (mapper.merge)
    join_min_inliers: int = 6  # 3D-3D correspondences a join's Sim(3) needs as inliers
    # A model that stops below this many images and below this share of the images left is a
    # false start: set aside while another initial pair is left, kept only if none grows larger.
    model_restart_size: int = 10  # 0: never
    model_restart_share: float = 0.8
    # Partitioned mapping (p35p_sfm.partition): clusters mapped as tasks, merged along shared images
    partition: Partition = "off"  # "auto": partition above partition_auto_min_images images
    # One process was faster or as fast at 600, 1200 and 2400 images on 2 workers; above 2400
    # not measured (docs/log/partitioned-mapping.md).
    partition_auto_min_images: int = 2400
    partition_max_images: int = 300  # images of a cluster before it is grown by its overlap
    partition_overlap: int = 50  # images a cluster takes from each neighbouring cluster
    # Run
    extract_colors: bool = True
    # -1: all cores. A fixed default here (all cores in [features] and [matching], whose results do
    # not depend on it): Ceres sums per thread, so the models depend on the count.
    num_threads: int = 2
    seed: int = 0

    def __post_init__(self) -> None:
        if self.exif_focal not in EXIF_FOCAL_MODES:
            raise ValueError(f"exif_focal must be one of {EXIF_FOCAL_MODES}, got {self.exif_focal!r}")
        self._check_partition()
        if not 0 < self.min_focal_ratio < self.max_focal_ratio:
            raise ValueError(
                f"need 0 < min_focal_ratio < max_focal_ratio, got {self.min_focal_ratio}, {self.max_focal_ratio}"
            )
        positive = (
            "init_min_num_inliers",
            "init_max_error",
            "abs_pose_max_error",
            "abs_pose_min_num_inliers",
            "max_reg_trials",
            "ba_local_max_num_iterations",
            "ba_local_max_refinements",
            "ba_global_max_num_iterations",
            "ba_global_max_refinements",
            "max_num_models",
            "filter_max_reproj_error",
            "exif_focal_sigma_ratio",
            "init_max_reg_trials",
            "init_num_trials",
            "ba_distortion_prior_sigma",
            "focal_sigma_flag_ratio",
            "init_max_homography_ratio",
            "focal_weak_sigma_ratio",
            "focal_revisit_min_change",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.abs_pose_min_num_inliers < 4:
            raise ValueError("abs_pose_min_num_inliers must be at least 4")
        if self.join_min_inliers < 3:
            raise ValueError("join_min_inliers must be at least 3 (a Sim(3) from fewer is not determined)")
        if self.ba_local_num_images < 2:
            raise ValueError("ba_local_num_images must be at least 2")
        if self.ba_global_images_ratio <= 1 or self.ba_global_points_ratio <= 1:
            raise ValueError("ba_global_*_ratio must be greater than 1")
        if not 0 <= self.abs_pose_min_inlier_ratio <= 1:
            raise ValueError("abs_pose_min_inlier_ratio must be in [0, 1]")
        if not 0 <= self.init_max_forward_motion <= 1:
            raise ValueError("init_max_forward_motion must be in [0, 1]")
        if self.num_threads == 0 or self.num_threads < -1:
            raise ValueError(f"num_threads must be -1 (all cores) or at least 1, got {self.num_threads}")
        if not 0 <= self.ba_distortion_corner_sigma < math.inf:
            raise ValueError(
                f"ba_distortion_corner_sigma must be finite and non-negative, got {self.ba_distortion_corner_sigma}"
            )
        if self.init_calibration_min_tracks < 0 or self.model_restart_size < 0:
            raise ValueError("init_calibration_min_tracks and model_restart_size must be non-negative")
        if not 0 <= self.model_restart_share <= 1:
            raise ValueError(f"model_restart_share must be in [0, 1], got {self.model_restart_share}")
        if self.ba_distortion_min_radius < 0 or self.ba_distortion_min_observations < 0:
            raise ValueError("ba_distortion_min_radius and ba_distortion_min_observations must be non-negative")
        if not 1 <= self.abs_pose_refinement_error_factor < math.inf:
            raise ValueError(
                f"abs_pose_refinement_error_factor must be finite and at least 1, got {self.abs_pose_refinement_error_factor}"
            )
        if not 1 <= self.focal_revisit_evidence_ratio < math.inf:
            raise ValueError(
                f"focal_revisit_evidence_ratio must be finite and at least 1, got {self.focal_revisit_evidence_ratio}"
            )
        if not 0 <= self.ba_global_growth_function_tolerance < 1:
            raise ValueError(
                f"ba_global_growth_function_tolerance must be in [0, 1), got {self.ba_global_growth_function_tolerance}"
            )
        if not self.focal_sigma_principal_point >= 0:
            raise ValueError(
                f"focal_sigma_principal_point must be non-negative, got {self.focal_sigma_principal_point}"
            )
        if self.seed < 0:
            raise ValueError("seed must be non-negative")
        if self.focal_sigma_tile_images < 2 or self.focal_sigma_tile_overlap < 0:
            raise ValueError(
                "focal_sigma_tile_images must be at least 2 and focal_sigma_tile_overlap non-negative, got "
                f"{self.focal_sigma_tile_images} and {self.focal_sigma_tile_overlap}"
            )

    def _check_partition(self) -> None:
        """The partitioned mapping's keys, and the solver choice its large models meet."""
        if self.partition not in PARTITION_MODES:
            raise ValueError(f"partition must be one of {PARTITION_MODES}, got {self.partition!r}")
        if self.partition_max_images < 2 or self.partition_auto_min_images < 2:
            raise ValueError("partition_max_images and partition_auto_min_images must be at least 2")
        if self.partition_overlap < 0:
            raise ValueError(f"partition_overlap must be non-negative, got {self.partition_overlap}")
        if self.ba_direct_sparse_max_images <= _DIRECT_DENSE_MAX_IMAGES:
            raise ValueError(
                f"ba_direct_sparse_max_images must be more than {_DIRECT_DENSE_MAX_IMAGES}, "
                f"got {self.ba_direct_sparse_max_images}"
            )


def incremental_mapper_options(config: MapperConfig) -> pycolmap.IncrementalMapperOptions:
    """pycolmap's ``IncrementalMapper`` options (initial pair, next images, filtering) from ``config``."""
    return pycolmap.IncrementalMapperOptions(
        init_min_num_inliers=config.init_min_num_inliers,
        init_max_error=config.init_max_error,
        init_max_forward_motion=config.init_max_forward_motion,
        init_min_tri_angle=config.init_min_tri_angle,
        init_max_reg_trials=config.init_max_reg_trials,
        abs_pose_max_error=config.abs_pose_max_error,
        abs_pose_min_num_inliers=config.abs_pose_min_num_inliers,
        abs_pose_min_inlier_ratio=config.abs_pose_min_inlier_ratio,
        ba_local_num_images=config.ba_local_num_images,
        min_focal_length_ratio=config.min_focal_ratio,
        max_focal_length_ratio=config.max_focal_ratio,
        max_extra_param=config.max_extra_param,
        filter_max_reproj_error=config.filter_max_reproj_error,
        filter_min_tri_angle=config.filter_min_tri_angle,
        max_reg_trials=config.max_reg_trials,
        num_threads=config.num_threads,
        random_seed=config.seed,
    )


def triangulator_options(
    config: MapperConfig, min_angle: float | None = None
) -> pycolmap.IncrementalTriangulatorOptions:
    """pycolmap's triangulator options from ``config``; ``min_angle`` (degrees) replaces ``tri_min_angle``."""
    return pycolmap.IncrementalTriangulatorOptions(
        create_max_angle_error=config.tri_create_max_angle_error,
        continue_max_angle_error=config.tri_continue_max_angle_error,
        merge_max_reproj_error=config.tri_merge_max_reproj_error,
        complete_max_reproj_error=config.tri_complete_max_reproj_error,
        min_angle=config.tri_min_angle if min_angle is None else min_angle,
        ignore_two_view_tracks=config.tri_ignore_two_view_tracks,
        min_focal_length_ratio=config.min_focal_ratio,
        max_focal_length_ratio=config.max_focal_ratio,
        max_extra_param=config.max_extra_param,
        random_seed=config.seed,
    )


def bundle_adjustment_options(
    config: MapperConfig, scope: Literal["local", "global"], *, robust: bool = False
) -> pycolmap.BundleAdjustmentOptions:
    """pycolmap's bundle adjustment options for a local or global adjustment; ``robust``: soft-L1 loss."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = config.ba_refine_focal_length
    options.refine_principal_point = config.ba_refine_principal_point
    options.refine_extra_params = config.ba_refine_extra_params
    options.print_summary = False
    options.ceres.max_num_images_direct_dense_cpu_solver = _DIRECT_DENSE_MAX_IMAGES
    options.ceres.max_num_images_direct_sparse_cpu_solver = config.ba_direct_sparse_max_images
    solver = options.ceres.solver_options
    # Ceres wants a real count; -1 means all cores.
    solver.num_threads = config.num_threads if config.num_threads > 0 else (os.cpu_count() or 1)
    solver.function_tolerance = 0.0
    solver.parameter_tolerance = 0.0
    solver.max_linear_solver_iterations = 100
    # Ceres runs a projected line search after every step of a problem with parameter bounds
    # (ours: mapper.priors), costing +35 % per iteration; the step is projected onto the bounds
    # anyway, and on our scenes the search changed no result (docs/benchmarks.md).
    solver.max_num_line_search_step_size_iterations = 0
    if scope == "local":
        # Loose tolerance: the local problem is re-solved after every registration anyway.
        solver.gradient_tolerance = 10.0
        solver.max_num_iterations = config.ba_local_max_num_iterations
    else:
        solver.gradient_tolerance = 1.0
        solver.max_num_iterations = config.ba_global_max_num_iterations
    if robust:
        options.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
        options.ceres.loss_function_scale = 1.0
    return options
