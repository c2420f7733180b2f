"""Registration measured against ground truth, for tests and ``scripts/bench_register.py``: a model
with one image taken out, and our estimator and stock pycolmap's re-run on the very 2D-3D
correspondences a registration found."""

from __future__ import annotations

import math
import time
from typing import Any

import pycolmap

from ..evaluate import pose_errors
from ..geometry import RansacOptions, estimate_pose_focal
from ..mapper import MapperConfig
from ..register import ImageResult


def model_without(model: pycolmap.Reconstruction, *names: str) -> pycolmap.Reconstruction:
    """A copy of ``model`` in which the images ``names`` are not registered (their observations
    removed; pycolmap deletes a point whose track drops below two observations)."""
    model = pycolmap.Reconstruction(model)
    for name in names:
        model.deregister_frame(model.find_image_with_name(name).frame_id)
    return model


def image_errors(
    pose: pycolmap.Rigid3d, focal: float, reference: pycolmap.Image, reference_from_model: pycolmap.Sim3d
) -> dict[str, float]:
    """Rotation (°), camera-centre (reference units) and relative focal error of one image's estimate.

    ``pose`` is in a model's frame, mapped onto ``reference``'s by ``reference_from_model``
    (see :func:`p35p_sfm.evaluate.pose_errors`); ``reference`` belongs to a reconstruction.
    """
    rotation, centre = pose_errors(pose, reference, reference_from_model)
    reference_focal = reference.camera.mean_focal_length()
    return {
        "rotation_error_deg": rotation,
        "centre_error": centre,
        "focal_error": abs(focal - reference_focal) / reference_focal,
    }


def rerun_estimators(result: ImageResult, width: int, height: int, mapper: MapperConfig) -> dict[str, dict[str, Any]]:
    """Ours and stock pycolmap on the correspondences ``result`` holds, same threshold and trial cap."""
    size = max(width, height)
    centre = (width / 2.0, height / 2.0)
    out: dict[str, dict[str, Any]] = {}

    options = RansacOptions(
        confidence=mapper.ransac_confidence,
        max_iterations=mapper.ransac_max_iterations,
        min_num_inliers=mapper.abs_pose_min_num_inliers,
        min_focal=mapper.min_focal_ratio * size,
        max_focal=mapper.max_focal_ratio * size,
    )
    start = time.perf_counter()
    ours = estimate_pose_focal(
        result.points2D, result.points3D, centre, max_error=mapper.abs_pose_max_error, options=options
    )
    seconds = time.perf_counter() - start
    out["ours"] = {
        "seconds": seconds,
        "estimate": None if ours is None else (ours.cam_from_world, ours.focal_length, ours.num_inliers),
    }

    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.estimate_focal_length = True
    estimation.ransac.max_error = mapper.abs_pose_max_error
    estimation.ransac.confidence = mapper.ransac_confidence
    estimation.ransac.max_num_trials = mapper.ransac_max_iterations
    estimation.ransac.random_seed = 0
    # "stock": pose + focal, the camera model ours estimates; "stock+k": also the radial
    # distortion, as the stock incremental mapper refines an image of unknown focal.
    for method, refine_distortion in (("stock", False), ("stock+k", True)):
        camera = pycolmap.Camera.create_from_model_name(0, "SIMPLE_RADIAL", 1.2 * size, width, height)
        refinement = pycolmap.AbsolutePoseRefinementOptions()
        refinement.refine_focal_length = True
        refinement.refine_extra_params = refine_distortion
        start = time.perf_counter()
        answer = (
            pycolmap.estimate_and_refine_absolute_pose(result.points2D, result.points3D, camera, estimation, refinement)
            if len(result.points2D) >= 4
            else None
        )
        seconds = time.perf_counter() - start
        out[method] = {
            "seconds": seconds,
            "estimate": None
            if answer is None
            else (answer["cam_from_world"], camera.mean_focal_length(), answer["num_inliers"]),
        }
    return out


def measure_registration(
    result: ImageResult,
    output_model: pycolmap.Reconstruction,
    truth: pycolmap.Reconstruction,
    truth_from_model: pycolmap.Sim3d,
    mapper: MapperConfig,
    *,
    truth_from_estimates: pycolmap.Sim3d | None = None,
) -> dict[str, Any]:
    """Errors against ground truth of one image's registration, and of estimators re-run on its correspondences.

    For leave-one-out tests and benchmarks. ``result`` is a row of :func:`register_images`
    and ``output_model`` its reconstruction; ``truth_from_model`` maps the model's frame onto
    ``truth``'s (see :func:`p35p_sfm.evaluate.pose_errors`); ``truth_from_estimates`` does so for
    the re-run estimators' poses, in the frame of the model before the image joined (default:
    ``truth_from_model``). On the very 2D-3D
    correspondences the registration found, our estimator and stock pycolmap (P4Pf, then
    refinement of pose and focal: ``"stock"``; also of the radial distortion: ``"stock+k"``)
    run again with the mapper's inlier threshold and trial cap. Returns ``name``,
    ``num_correspondences`` and one dict per method (``"register"``, ``"ours"``, ``"stock"``,
    ``"stock+k"``) with ``success`` (a pose the mapper's acceptance rule takes), ``num_inliers``,
    ``seconds`` (NaN for ``"register"``) and, for a pose returned, ``rotation_error_deg``,
    ``centre_error`` and ``focal_error`` (relative); an image not registered gets ``reason``
    in its ``"register"`` dict instead.
    """
    truth_image = truth.find_image_with_name(result.name)
    width, height = truth.cameras[truth_image.camera_id].width, truth.cameras[truth_image.camera_id].height
    rows: dict[str, Any] = {"name": result.name, "num_correspondences": result.num_correspondences}

    # Success is the mapper's acceptance rule: enough inliers, and a large enough share of them.
    min_inliers = max(mapper.abs_pose_min_num_inliers, mapper.abs_pose_min_inlier_ratio * result.num_correspondences)

    if result.registered:
        image = output_model.images[result.image_id]
        rows["register"] = {"success": result.num_inliers >= min_inliers, "num_inliers": result.num_inliers}
        rows["register"] |= {"seconds": math.nan} | image_errors(
            image.cam_from_world(), result.focal.focal_length, truth_image, truth_from_model
        )
    else:
        rows["register"] = {"success": False, "reason": result.reason, "num_inliers": result.num_inliers}
    estimates_sim3 = truth_from_model if truth_from_estimates is None else truth_from_estimates
    for method, outcome in rerun_estimators(result, width, height, mapper).items():
        estimate = outcome["estimate"]
        rows[method] = {"success": False, "num_inliers": 0, "seconds": outcome["seconds"]}
        if estimate is not None:
            pose, focal, inliers = estimate
            rows[method] |= {"success": inliers >= min_inliers, "num_inliers": inliers}
            rows[method] |= image_errors(pose, focal, truth_image, estimates_sim3)
    return rows
