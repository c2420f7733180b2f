"""The re-registration protocol (MegaScenes' test of COLMAP's registrator), for ``scripts/bench_register.py``
and its tests.

From a full model of a scene, a random share of the registered images is taken out (the model
without them: their observations removed, points left with fewer than two observations gone);
the images are registered back with :func:`p35p_sfm.register.register_images` (focal length
unknown) and each comes out compared with its camera in the full model. Beside ``register``,
on the very same 2D-3D correspondences: our estimator and ``estimate_and_refine_absolute_pose``
(:func:`~p35p_sfm.testing.registration.rerun_estimators`), and pycolmap's own incremental
mapper registering the images as next images into the same reduced model from the same working
database (:func:`register_with_pycolmap_mapper`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..features import FeaturesConfig
from ..mapper import MapperConfig
from ..matching import MatchingConfig
from ..register import RegisterConfig, RegisterResult, register_images
from .registration import image_errors, measure_registration, model_without

#: The methods a draw is measured for: the ``register`` pipeline, our estimator and
#: ``estimate_and_refine_absolute_pose`` (without and with radial refinement) on its
#: correspondences, and pycolmap's mapper registering the same images from the same database.
METHODS = ("register", "ours", "stock", "stock+k", "mapper")


def draw_removed(model: pycolmap.Reconstruction, fraction: float, seed: int) -> list[str]:
    """Names of ``fraction`` of ``model``'s registered images (rounded, at least one, at most all
    but three), drawn with ``numpy.random.default_rng(seed)``; sorted."""
    names = sorted(image.name for image in model.images.values() if image.has_pose)
    if not 0 < fraction < 1:
        raise ValueError(f"fraction must be in (0, 1), got {fraction}")
    if len(names) < 4:
        raise ValueError(f"the model has {len(names)} registered images: at least 4 are needed to keep 3")
    count = min(len(names) - 3, max(1, math.floor(fraction * len(names) + 0.5)))
    chosen = np.random.default_rng(seed).choice(len(names), size=count, replace=False)
    return sorted(names[int(i)] for i in chosen)


def distinct_draws(model: pycolmap.Reconstruction, fraction: float, count: int) -> list[tuple[int, list[str]]]:
    """``count`` different draws of :func:`draw_removed` as ``(seed, names)``, seeds 0, 1, ...

    A seed whose draw repeats an earlier one is passed over (on a small model two seeds can draw
    the same images: sacre-coeur's 10 images, a quarter out, have 210 draws); fewer than
    ``count`` only when the model has fewer different draws than that.
    """
    draws: list[tuple[int, list[str]]] = []
    seen: set[tuple[str, ...]] = set()
    seed = 0
    while len(draws) < count and seed < 100 * count:  # bounded: every draw found long before
        names = draw_removed(model, fraction, seed)
        if tuple(names) not in seen:
            seen.add(tuple(names))
            draws.append((seed, names))
        seed += 1
    return draws


def reduced_model(model: pycolmap.Reconstruction, names: Sequence[str]) -> pycolmap.Reconstruction:
    """``model`` without the images ``names``, checked to be a valid model (see :func:`check_model`).

    The images leave the model altogether (their frames, and cameras nobody else uses, go with
    them), so that nothing of their full-model cameras reaches a registration; points left with
    fewer than two observations are deleted (COLMAP does so when an observation goes).
    """
    missing = [name for name in names if model.find_image_with_name(name) is None]
    if missing:
        raise ValueError(f"not in the model: {missing}")
    reduced = model_without(model, *names)
    reduced.tear_down()
    check_model(reduced)
    return reduced


def check_model(model: pycolmap.Reconstruction) -> None:
    """Raise ``ValueError`` unless ``model`` is consistent and usable as a model to register into.

    Checked: pycolmap's own consistency test, at least three registered images, every track of
    two or more observations that point back at the point, and every registered image observing
    some point.
    """
    problems = []
    if not model.is_valid():
        problems.append("pycolmap finds it inconsistent")
    registered = {image_id for image_id, image in model.images.items() if image.has_pose}
    if len(registered) < 3:
        problems.append(f"{len(registered)} registered images")
    for point3D_id, point in model.points3D.items():
        elements = point.track.elements
        if len(elements) < 2:
            problems.append(f"point {point3D_id} has {len(elements)} observation(s)")
        for element in elements:
            if element.image_id not in registered:
                problems.append(f"point {point3D_id} is observed by unregistered image {element.image_id}")
            elif model.images[element.image_id].points2D[element.point2D_idx].point3D_id != point3D_id:
                problems.append(f"point {point3D_id}: image {element.image_id} does not point back")
    problems += [
        f"image {model.images[i].name} observes no point" for i in registered if model.images[i].num_points3D == 0
    ]
    if problems:
        shown = "; ".join(problems[:5]) + (f"; and {len(problems) - 5} more" if len(problems) > 5 else "")
        raise ValueError(f"not a valid model: {shown}")


def reference_from_model(
    model: pycolmap.Reconstruction, reference: pycolmap.Reconstruction, names: Sequence[str]
) -> pycolmap.Sim3d:
    """The Sim3 mapping ``model``'s frame onto ``reference``'s, fitted on the camera centres of ``names``."""
    source = np.array([model.find_image_with_name(n).projection_center() for n in names])
    target = np.array([reference.find_image_with_name(n).projection_center() for n in names])
    sim3 = pycolmap.estimate_sim3d(source, target)
    if sim3 is None:
        raise ValueError(f"no Sim3 from the centres of {len(names)} images")
    return sim3


def register_with_pycolmap_mapper(
    model: pycolmap.Reconstruction, database: Path, names: Sequence[str], *, num_threads: int = 2, seed: int = 0
) -> tuple[pycolmap.Reconstruction, dict[str, float]]:
    """pycolmap's ``IncrementalMapper`` registering images ``names`` of ``database`` into a copy of ``model``.

    As the stock incremental pipeline does for a next image, with its default options: each
    image by ``register_next_image`` (P4Pf for a camera without a prior focal length, then
    refinement of pose, focal and radial term), then ``triangulate_image`` and
    ``iterative_local_refinement``; images that fail are tried again while others join.
    ``database`` holds ``model``'s images under its ids (the working database ``register``
    keeps) and the new images with their matches. Returns the model and the seconds each
    registered image took.
    """
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads, options.random_seed = num_threads, seed
    mapper_options = options.get_mapper()
    triangulation = options.get_triangulation()
    local_bundle = options.get_local_bundle_adjustment()
    rec = pycolmap.Reconstruction(model)
    rec.tear_down()
    with pycolmap.Database.open(database) as db:
        cache = pycolmap.DatabaseCache.create(
            db,
            pycolmap.DatabaseCacheOptions(
                min_num_matches=options.min_num_matches,
                image_names={image.name for image in rec.images.values()} | set(names),
                load_all_images=True,
            ),
        )
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)
    ids = {image.name: image_id for image_id, image in rec.images.items()}
    missing = [name for name in names if name not in ids]
    if missing:
        raise ValueError(f"not in {database}: {missing}")
    seconds: dict[str, float] = {}
    pending = list(names)
    while pending:
        for name in pending:
            start = time.perf_counter()
            if mapper.register_next_image(mapper_options, ids[name]):
                mapper.triangulate_image(triangulation, ids[name])
                mapper.iterative_local_refinement(
                    options.ba_local_max_refinements,
                    options.ba_local_max_refinement_change,
                    mapper_options,
                    local_bundle,
                    triangulation,
                    ids[name],
                )
                seconds[name] = time.perf_counter() - start
        still = [name for name in pending if name not in seconds]
        if len(still) == len(pending):
            break
        pending = still
    mapper.end_reconstruction(False)
    return rec, seconds


@dataclass
class Draw:
    """One draw of the protocol, registered back by ``register`` and by pycolmap's mapper (:func:`reregister`)."""

    removed: list[str]  # the images taken out and registered back
    kept: list[str]  # the images of the reduced model
    result: RegisterResult  # ``register``'s, with the correspondences it found per image
    register_seconds: float  # the whole ``register_images`` call
    mapper_model: pycolmap.Reconstruction  # pycolmap's mapper's model after registering the images
    mapper_seconds: dict[str, float]  # per image it registered


def reregister(
    full: pycolmap.Reconstruction,
    database: Path,
    image_dir: Path,
    removed: Sequence[str],
    work: Path,
    *,
    features: FeaturesConfig,
    matching: MatchingConfig,
    mapper: MapperConfig,
    register: RegisterConfig | None = None,
) -> Draw:
    """``full`` without ``removed``, the images registered back by ``register`` and by pycolmap's mapper.

    ``database`` is ``full``'s (image ids as in the model), ``image_dir`` holds the removed
    images. ``register`` keeps its working database in ``work`` and pycolmap's mapper registers
    from it, so both see the same matches.
    """
    reduced = reduced_model(full, removed)
    work.mkdir(parents=True, exist_ok=True)
    working = work / "working.db"
    paths = [image_dir / name for name in removed]
    steps = {"features": features, "matching": matching, "mapper": mapper, "config": register}
    start = time.perf_counter()
    result = register_images(reduced, database, paths, database_out=working, **steps)
    register_seconds = time.perf_counter() - start
    theirs, mapper_seconds = register_with_pycolmap_mapper(
        reduced, working, removed, num_threads=mapper.num_threads, seed=mapper.seed
    )
    kept = sorted(image.name for image in reduced.images.values() if image.has_pose)
    return Draw(list(removed), kept, result, register_seconds, theirs, mapper_seconds)


def measure_draw(draw: Draw, full: pycolmap.Reconstruction, mapper: MapperConfig) -> list[dict[str, Any]]:
    """Every method of :data:`METHODS` on one draw, against the cameras of ``full``.

    Returns one row per removed image: ``name``, ``num_correspondences`` and per method a dict
    with ``success``, ``num_inliers`` (for ``"mapper"``: the image's observations after
    triangulation), ``seconds`` (``register``'s: its call over the images) and, for a pose,
    :func:`~p35p_sfm.testing.registration.image_errors`. ``register``'s and the mapper's models
    are aligned onto ``full`` by a Sim3 fitted on the kept images; the estimators re-run on
    ``register``'s correspondences give poses in the reduced model's frame, which is ``full``'s.
    """
    ours_sim3 = reference_from_model(draw.result.reconstruction, full, draw.kept)
    theirs_sim3 = reference_from_model(draw.mapper_model, full, draw.kept)
    rows = []
    for image_result in draw.result.images:
        row = measure_registration(
            image_result, draw.result.reconstruction, full, ours_sim3, mapper, truth_from_estimates=pycolmap.Sim3d()
        )
        row["register"]["seconds"] = draw.register_seconds / len(draw.removed)
        # An image the mapper could not register is not in its model at all (torn down).
        image = draw.mapper_model.find_image_with_name(image_result.name)
        registered = image is not None and image.has_pose
        cell: dict[str, Any] = {"success": registered, "num_inliers": image.num_points3D if registered else 0}
        cell["seconds"] = draw.mapper_seconds.get(image_result.name, math.nan)
        if registered:
            reference = full.find_image_with_name(image_result.name)
            cell |= image_errors(image.cam_from_world(), image.camera.mean_focal_length(), reference, theirs_sim3)
        row["mapper"] = cell
        rows.append(row)
    return rows


def summarize_draws(rows: Sequence[dict[str, Any]], methods: Sequence[str] = METHODS) -> dict[str, Any]:
    """Per method over the rows of a scene's draws: registration rate and error medians / maxima.

    ``registered`` counts successes over attempts; ``rate`` is their share. Errors are over the
    successful registrations: ``focal_error_median`` / ``_max``, ``rotation_error_deg_median``
    / ``_max``, ``centre_error_median`` / ``_max``.
    """
    summary: dict[str, Any] = {}
    for method in methods:
        good = [row[method] for row in rows if row[method]["success"]]
        entry: dict[str, Any] = {"registered": len(good), "attempts": len(rows), "rate": len(good) / max(1, len(rows))}
        for key in ("focal_error", "rotation_error_deg", "centre_error"):
            values = [cell[key] for cell in good if key in cell and math.isfinite(cell[key])]
            if values:
                entry[f"{key}_median"] = float(np.median(values))
                entry[f"{key}_max"] = float(np.max(values))
        summary[method] = entry
    return summary
