"""Joining two models of one database into one.

Incremental mapping starts a new model where the next images cannot register (too few 2D-3D
inliers across a weak link); partitioned mapping maps clusters apart. Either way, two models of
one database may belong together. :func:`join_models` takes any two such models:

1. correspondences: the database's verified 2D-2D matches between an image of one model and an
   image of the other (and the 2D points of images both models hold) whose 2D points both models
   triangulated give 3D-3D correspondences through the models' tracks
   (:func:`find_model_correspondences`);
2. a robust Sim(3) ``a_from_b`` (RANSAC over three correspondences with local refinement; an
   error is a distance relative to the point's depth, so no threshold depends on the models'
   arbitrary scales: :func:`estimate_model_alignment`), which needs ``join_min_inliers`` inliers
   holding a share of the matches;
3. one model of both: the second's frames and points moved by the Sim(3) (an image both hold
   keeps the pose and focal of the model where it observes more points; differing focal lengths
   are reported), the corresponding points merged, then the global refinement of the mapper
   (track completion and merging by pycolmap's triangulator, retriangulation, adjustments with
   our intrinsics priors, filtering), or only the seam's adjustment (``adjust="seam"``:
   partitioned mapping's clusters, adjusted together afterwards);
4. kept only if no image lost its registration or fell below ``abs_pose_min_num_inliers``
   observations (unless it had fewer before), ``join_min_inliers`` points are still seen from
   both models (a wrong Sim(3) leaves the models side by side, each fitting itself), and the
   joint mean reprojection error stays within the models' own; else the models are left apart,
   with the reason in the :class:`JoinReport`.

Neither input model is modified.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import pycolmap

from ..events import Observer
from .bundle import adjust_seam, refine_globally
from .observations import point3D_id_lookup, points3D_xyz
from .options import MapperConfig
from .session import MappingSession, image_not_of_database

logger = logging.getLogger(__name__)

#: A 3D-3D correspondence is a Sim(3) inlier when the points lie within this share of their depth
#: (distance to the camera that matched them) apart, in both models' scales.
_MAX_RELATIVE_ERROR = 0.05
#: The joined model's mean reprojection error may exceed the larger of the models' own by this
#: factor (its cross-model observations are new and a little worse).
_REPROJECTION_TOLERANCE = 1.1
#: Share of the correspondences (by votes) a Sim(3) must explain: chance inliers among wrong
#: matches are a few of many.
_MIN_INLIER_SHARE = 0.3
_RANSAC_CONFIDENCE = 0.9999
_RANSAC_MAX_ITERATIONS = 2000
_LOCAL_REFINEMENTS = 3


@dataclass(frozen=True)
class ModelCorrespondences:
    """3D-3D correspondences between two models (one row each, distinct point pairs).

    A true point pair is found by every matched image pair that sees it, a wrong match gives a
    pair of its own: ``votes`` weigh the pairs.

    ``depth_a`` / ``depth_b``: distance of each point to the centre of a camera of its model that
    observes it through the matches (a scale for its position error).
    """

    point3D_ids_a: np.ndarray  # (N,) uint64
    point3D_ids_b: np.ndarray
    xyz_a: np.ndarray  # (N, 3)
    xyz_b: np.ndarray
    depth_a: np.ndarray  # (N,)
    depth_b: np.ndarray
    votes: np.ndarray  # (N,) how many matches (or shared 2D points) found each pair
    num_image_pairs: int  # image pairs across the models with verified matches
    num_matches: int  # their verified matches, plus the 2D points of images in both models
    num_shared_images: int

    def __len__(self) -> int:
        return len(self.point3D_ids_a)


@dataclass(frozen=True)
class JoinReport:
    """How an attempt to join two models went (``summary.json``'s ``joined`` entries)."""

    joined: bool
    reason: str  # "joined", or why the models were left apart
    num_images: tuple[int, int]  # registered images of the two models
    num_shared_images: int = 0
    num_image_pairs: int = 0
    num_matches: int = 0
    num_correspondences: int = 0  # 3D-3D
    num_inliers: int = 0  # of the Sim(3)
    inlier_share: float | None = None  # of the correspondences' votes (matches) its inliers hold
    sim3_residual: float | None = None  # median relative error (distance / depth) of its inliers
    sim3_scale: float | None = None  # of a_from_b
    reprojection_errors: tuple[float, float] = (0.0, 0.0)  # the models' own mean, pixels
    joint_reprojection_error: float | None = None  # the joined model's, before it was kept or not
    num_registered: int = 0  # images registered in the joined model
    num_points3D: int = 0
    # Images both models hold whose focal lengths differ by more than focal_revisit_min_change:
    # {image, kept_from ("a"/"b": where the image observes more points), focal_kept, focal_other,
    # relative}; the adjustment goes on from the kept one.
    focal_disagreements: tuple[dict[str, Any], ...] = ()

    def to_dict(self) -> dict:
        """Plain data (JSON)."""
        return asdict(self)


@dataclass(frozen=True)
class JoinResult:
    """The joined model (None when the models were left apart), the Sim(3) and the report."""

    model: pycolmap.Reconstruction | None
    a_from_b: pycolmap.Sim3d | None
    report: JoinReport


def linked_models(
    models: Mapping[int, pycolmap.Reconstruction], graph: pycolmap.CorrespondenceGraph
) -> set[tuple[int, int]]:
    """Keys ``(k, m)``, ``k < m``, of the models that share an image or whose images some verified
    matches link (one pass over the correspondence graph's image pairs)."""
    owners: dict[int, set[int]] = {}
    for key, model in models.items():
        for image_id in model.reg_image_ids():
            owners.setdefault(image_id, set()).add(key)
    linked: set[tuple[int, int]] = set()
    for keys in owners.values():
        linked.update((k, m) for k in keys for m in keys if k < m)
    for pair_id, count in graph.num_matches_between_all_images().items():
        i, j = pycolmap.pair_id_to_image_pair(pair_id)
        if count and i in owners and j in owners:
            linked.update((min(k, m), max(k, m)) for k in owners[i] for m in owners[j] if k != m)
    return linked


def _cross_pairs(ids_a: set[int], ids_b: set[int], graph: pycolmap.CorrespondenceGraph) -> list[tuple[int, int]]:
    """(image of A, image of B) pairs with verified matches, neither image in both models."""
    shared = ids_a & ids_b
    pairs = []
    for pair_id, count in graph.num_matches_between_all_images().items():
        if count == 0:
            continue
        i, j = pycolmap.pair_id_to_image_pair(pair_id)
        if i in shared or j in shared:
            continue
        if i in ids_a and j in ids_b:
            pairs.append((i, j))
        elif j in ids_a and i in ids_b:
            pairs.append((j, i))
    return sorted(pairs)


def find_model_correspondences(
    model_a: pycolmap.Reconstruction, model_b: pycolmap.Reconstruction, graph: pycolmap.CorrespondenceGraph
) -> ModelCorrespondences:
    """3D-3D correspondences of two models of the database whose correspondence graph is ``graph``."""
    ids_a, ids_b = set(model_a.reg_image_ids()), set(model_b.reg_image_ids())
    lookup_a: dict[int, np.ndarray] = {}
    lookup_b: dict[int, np.ndarray] = {}

    def lookup(model: pycolmap.Reconstruction, cache: dict[int, np.ndarray], image_id: int) -> np.ndarray:
        if image_id not in cache:
            cache[image_id] = point3D_id_lookup(model.images[image_id])
        return cache[image_id]

    invalid = np.uint64(pycolmap.INVALID_POINT3D_ID)
    rows: list[np.ndarray] = []  # (point A, point B, image A, image B)
    num_matches = 0
    pairs = _cross_pairs(ids_a, ids_b, graph)
    for i, j in pairs:
        matches = graph.extract_matches_between_images(i, j).astype(np.int64)
        num_matches += len(matches)
        pa, pb = lookup(model_a, lookup_a, i)[matches[:, 0]], lookup(model_b, lookup_b, j)[matches[:, 1]]
        keep = (pa != invalid) & (pb != invalid)
        rows.append(np.stack([pa[keep], pb[keep], _column(keep, i), _column(keep, j)], axis=1))
    shared = sorted(ids_a & ids_b)
    for i in shared:
        pa, pb = lookup(model_a, lookup_a, i), lookup(model_b, lookup_b, i)
        num_matches += len(pa)
        keep = (pa != invalid) & (pb != invalid)
        rows.append(np.stack([pa[keep], pb[keep], _column(keep, i), _column(keep, i)], axis=1))
    table = np.concatenate(rows) if rows else np.zeros((0, 4), np.uint64)
    # One row per point pair (the first image pair that found it gives the depths).
    _, first, votes = np.unique(table[:, :2], axis=0, return_index=True, return_counts=True)
    order = np.argsort(first)
    table, votes = table[first[order]], votes[order]
    xyz_a = points3D_xyz(model_a, table[:, 0])
    xyz_b = points3D_xyz(model_b, table[:, 1])
    return ModelCorrespondences(
        point3D_ids_a=table[:, 0].astype(np.uint64),
        point3D_ids_b=table[:, 1].astype(np.uint64),
        xyz_a=xyz_a,
        xyz_b=xyz_b,
        depth_a=_depths(model_a, xyz_a, table[:, 2]),
        depth_b=_depths(model_b, xyz_b, table[:, 3]),
        votes=votes,
        num_image_pairs=len(pairs),
        num_matches=num_matches,
        num_shared_images=len(shared),
    )


def _column(keep: np.ndarray, image_id: int) -> np.ndarray:
    return np.full(int(keep.sum()), image_id, dtype=np.uint64)


def _depths(model: pycolmap.Reconstruction, xyz: np.ndarray, image_ids: np.ndarray) -> np.ndarray:
    centres = {int(i): model.images[int(i)].projection_center() for i in np.unique(image_ids)}
    if not len(xyz):
        return np.zeros(0)
    return np.linalg.norm(xyz - np.array([centres[int(i)] for i in image_ids]), axis=1)


def _relative_errors(sim3: pycolmap.Sim3d, correspondences: ModelCorrespondences) -> np.ndarray:
    """|x_a − T x_b| over the depth, the larger of the two models' (in A's and B's scale)."""
    matrix = sim3.matrix()
    moved = correspondences.xyz_b @ matrix[:, :3].T + matrix[:, 3]
    distance = np.linalg.norm(correspondences.xyz_a - moved, axis=1)
    depth = np.minimum(correspondences.depth_a, sim3.scale * correspondences.depth_b)
    return distance / np.maximum(depth, 1e-12)


def _fit(correspondences: ModelCorrespondences, rows: np.ndarray) -> pycolmap.Sim3d | None:
    sim3 = pycolmap.estimate_sim3d(correspondences.xyz_b[rows], correspondences.xyz_a[rows])
    if sim3 is None or not (math.isfinite(sim3.scale) and sim3.scale > 0):
        return None
    return sim3


def estimate_model_alignment(
    correspondences: ModelCorrespondences,
    max_relative_error: float = _MAX_RELATIVE_ERROR,
    seed: int = 0,
) -> tuple[pycolmap.Sim3d, np.ndarray] | None:
    """Robust ``a_from_b`` from 3D-3D correspondences: (Sim(3), inlier mask), None below 3 inliers.

    RANSAC over minimal samples of three, each better model refined on its inliers (least
    squares, ``_LOCAL_REFINEMENTS`` times); an inlier lies within ``max_relative_error`` of its
    depth (:func:`_relative_errors`), a scale-free test.
    """
    n = len(correspondences)
    if n < 3:
        return None
    rng = np.random.default_rng(seed)
    best: tuple[pycolmap.Sim3d, np.ndarray] | None = None
    best_count = 2
    iterations, k = _RANSAC_MAX_ITERATIONS, 0
    while k < iterations:
        k += 1
        sim3 = _fit(correspondences, rng.choice(n, 3, replace=False))
        if sim3 is None:
            continue
        inliers = _relative_errors(sim3, correspondences) < max_relative_error
        if inliers.sum() <= best_count:
            continue
        for _ in range(_LOCAL_REFINEMENTS):
            refined = _fit(correspondences, np.flatnonzero(inliers))
            if refined is None:
                break
            refined_inliers = _relative_errors(refined, correspondences) < max_relative_error
            if refined_inliers.sum() < inliers.sum():
                break
            sim3, inliers = refined, refined_inliers
        best, best_count = (sim3, inliers), int(inliers.sum())
        ratio = best_count / n
        if ratio >= 1:
            break
        iterations = min(_RANSAC_MAX_ITERATIONS, math.ceil(math.log(1 - _RANSAC_CONFIDENCE) / math.log(1 - ratio**3)))
    return best


def _copy_pose(rec: pycolmap.Reconstruction, source: pycolmap.Reconstruction, frame_id: int, pose) -> None:
    frame = rec.frames[frame_id]
    for data_id in source.frames[frame_id].image_ids:
        camera_id = source.images[data_id.id].camera_id
        rec.cameras[camera_id].params = source.cameras[camera_id].params
    frame.rig_from_world = pose


def _support(model: pycolmap.Reconstruction, frame_id: int) -> int:
    """Observations of 3D points in a frame's images: how well the model determines its pose and cameras."""
    return sum(model.images[data_id.id].num_points3D for data_id in model.frames[frame_id].image_ids)


def _focal_disagreements(
    model_a: pycolmap.Reconstruction, model_b: pycolmap.Reconstruction, frame_id: int, kept: str, min_change: float
) -> list[dict[str, Any]]:
    """The images of a frame both models hold whose focal lengths differ by more than ``min_change``
    (relative to the one kept, from model ``kept``: "a" or "b")."""
    found = []
    for data_id in model_a.frames[frame_id].image_ids:
        image = model_a.images[data_id.id]
        focal_a = model_a.cameras[image.camera_id].mean_focal_length()
        focal_b = model_b.cameras[image.camera_id].mean_focal_length()
        focal_kept, focal_other = (focal_a, focal_b) if kept == "a" else (focal_b, focal_a)
        relative = abs(focal_other - focal_kept) / focal_kept
        if relative > min_change:
            found.append(
                {
                    "image": image.name,
                    "kept_from": kept,
                    "focal_kept": focal_kept,
                    "focal_other": focal_other,
                    "relative": relative,
                }
            )
    return found


def _assemble(
    session: MappingSession,
    model_a: pycolmap.Reconstruction,
    model_b: pycolmap.Reconstruction,
    a_from_b: pycolmap.Sim3d,
) -> tuple[dict[int, int], dict[int, int], list[dict[str, Any]]]:
    """Fill the session's (empty, loaded) model with A and the moved B: new point ids of A's and
    B's, and the focal disagreements of the images both hold.

    A frame both models hold takes its pose and cameras from the model where its images observe
    more points (A's on a tie, and for frames the session holds); B's observations of 2D points A already observes are left out
    (the track merging joins what belongs together).
    """
    rec = session.reconstruction
    manager = session.observation_manager
    frames_a = set(model_a.reg_frame_ids())
    frames_b = set(model_b.reg_frame_ids())
    disagreements: list[dict[str, Any]] = []
    for frame_id in sorted(frames_a | frames_b):
        # A held frame (of A) keeps its pose whatever B says.
        from_b = frame_id not in frames_a or (
            frame_id in frames_b
            and frame_id not in session.held_frame_ids
            and _support(model_b, frame_id) > _support(model_a, frame_id)
        )
        if frame_id in frames_a and frame_id in frames_b:
            min_change = session.config.focal_revisit_min_change
            disagreements += _focal_disagreements(model_a, model_b, frame_id, "b" if from_b else "a", min_change)
        if from_b:
            pose = a_from_b.transform_camera_world(model_b.frames[frame_id].rig_from_world)
            _copy_pose(rec, model_b, frame_id, pose)
        else:
            _copy_pose(rec, model_a, frame_id, model_a.frames[frame_id].rig_from_world)
        manager.register_frame(frame_id)
    taken: set[tuple[int, int]] = set()
    new_ids: list[dict[int, int]] = [{}, {}]
    matrix = a_from_b.matrix()
    for index, (model, transform) in enumerate(((model_a, None), (model_b, matrix))):
        for point3D_id, point in model.points3D.items():
            elements = [
                (e.image_id, e.point2D_idx) for e in point.track.elements if (e.image_id, e.point2D_idx) not in taken
            ]
            if len(elements) < 2:
                continue
            taken.update(elements)
            xyz = point.xyz if transform is None else transform[:, :3] @ point.xyz + transform[:, 3]
            track = pycolmap.Track([pycolmap.TrackElement(i, j) for i, j in elements])
            new_ids[index][point3D_id] = manager.add_point3D(xyz, track, point.color)
    return new_ids[0], new_ids[1], disagreements


def _merge_corresponding(
    session: MappingSession,
    correspondences: ModelCorrespondences,
    inliers: np.ndarray,
    ids_a: dict[int, int],
    ids_b: dict[int, int],
) -> int:
    """Merge the Sim(3)-inlier point pairs (each A point with one B point at most); how many."""
    manager = session.observation_manager
    points3D = session.reconstruction.points3D
    merged: set[int] = set()
    count = 0
    for row in np.flatnonzero(inliers):
        a = ids_a.get(int(correspondences.point3D_ids_a[row]))
        b = ids_b.get(int(correspondences.point3D_ids_b[row]))
        if a is None or b is None or a in merged or b in merged or a not in points3D or b not in points3D:
            continue
        merged.add(manager.merge_points3D(a, b))
        merged.update((a, b))
        count += 1
    return count


def _observation_counts(model: pycolmap.Reconstruction) -> dict[int, int]:
    return {i: model.images[i].num_points3D for i in model.reg_image_ids()}


def _checked_alignment(
    correspondences: ModelCorrespondences, config: MapperConfig, found: dict[str, Any]
) -> tuple[tuple[pycolmap.Sim3d, np.ndarray] | None, str]:
    """The robust Sim(3) (``a_from_b``, inlier mask) when it holds, else None and why.

    Adds what it measured to ``found`` (inliers, their share of the matches, residual, scale).
    """
    if len(correspondences) < config.join_min_inliers:
        return None, f"{len(correspondences)} 3D-3D correspondences (< {config.join_min_inliers})"
    alignment = estimate_model_alignment(correspondences, seed=config.seed)
    found["num_inliers"] = 0 if alignment is None else int(alignment[1].sum())
    if alignment is None or found["num_inliers"] < config.join_min_inliers:
        return None, f"{found['num_inliers']} Sim(3) inliers (< {config.join_min_inliers})"
    a_from_b, inliers = alignment
    found["inlier_share"] = float(correspondences.votes[inliers].sum() / correspondences.votes.sum())
    if found["inlier_share"] < _MIN_INLIER_SHARE:
        share = 100 * found["inlier_share"]
        return None, f"Sim(3) inliers hold {share:.0f} % of the matches (< {100 * _MIN_INLIER_SHARE:.0f} %)"
    found["sim3_residual"] = float(np.median(_relative_errors(a_from_b, correspondences)[inliers]))
    found["sim3_scale"] = float(a_from_b.scale)
    return alignment, ""


def join_models(
    model_a: pycolmap.Reconstruction,
    model_b: pycolmap.Reconstruction,
    database_cache: pycolmap.DatabaseCache,
    config: MapperConfig,
    *,
    keypoints: dict[int, np.ndarray] | None = None,
    observers: Sequence[Observer] = (),
    held_frame_ids: Collection[int] = (),
    held_camera_ids: Collection[int] = (),
    adjust: Literal["all", "seam"] = "all",
) -> JoinResult:
    """One model of ``model_a`` and ``model_b``, two models of the database of ``database_cache``.

    The joined model lives in ``model_a``'s frame and scale, and holds every registered image of
    both. ``config``: the mapper's (adjustment, filtering, the registration threshold
    ``abs_pose_min_num_inliers`` and ``join_min_inliers``); ``keypoints`` and ``observers`` as for
    :class:`MappingSession` (the global refinement's events go to the observers);
    ``held_frame_ids`` (of ``model_a``) and ``held_camera_ids`` stay fixed in the adjustments.
    ``adjust``: "all", the mapper's global refinement of the joined model; "seam", only the
    images along the seam (:func:`_seam_frame_ids`, :func:`bundle.adjust_seam`), each model's
    interior held as it adjusted it: for models that a global refinement will adjust together
    afterwards anyway (partitioned mapping's clusters).

    Returns a :class:`JoinResult` whose ``model`` is None, and whose report says why, when the
    models share no correspondences, their Sim(3) does not hold, or the joined model is worse.
    """
    sizes = (model_a.num_reg_images(), model_b.num_reg_images())
    errors = (float(model_a.compute_mean_reprojection_error()), float(model_b.compute_mean_reprojection_error()))

    def apart(reason: str, **fields) -> JoinResult:
        logger.info("models of %d and %d images left apart: %s", *sizes, reason)
        return JoinResult(None, None, JoinReport(False, reason, sizes, reprojection_errors=errors, **fields))

    mismatch = image_not_of_database(database_cache, model_a, model_b)
    if mismatch:
        return apart(mismatch)
    correspondences = find_model_correspondences(model_a, model_b, database_cache.correspondence_graph)
    found: dict[str, Any] = {
        "num_shared_images": correspondences.num_shared_images,
        "num_image_pairs": correspondences.num_image_pairs,
        "num_matches": correspondences.num_matches,
        "num_correspondences": len(correspondences),
    }
    alignment, reason = _checked_alignment(correspondences, config, found)
    if alignment is None:
        return apart(reason, **found)
    a_from_b = alignment[0]
    session = MappingSession(database_cache, config, observers, keypoints)
    session.held_frame_ids = set(held_frame_ids)
    session.held_camera_ids = set(held_camera_ids)
    rec = pycolmap.Reconstruction()
    session.begin_model(rec)
    _join_into(session, model_a, model_b, correspondences, alignment, found, adjust)
    session.end_model(discard=False)
    found |= {
        "joint_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "num_registered": rec.num_reg_images(),
        "num_points3D": rec.num_points3D(),
    }
    reason = _worse_than_apart(rec, model_a, model_b, config, max(errors))
    if reason:
        return apart(reason, **found)
    logger.info(
        "joined models of %d and %d images: %d images, %d points, mean reprojection error %.2f px",
        *sizes,
        rec.num_reg_images(),
        rec.num_points3D(),
        found["joint_reprojection_error"],
    )
    return JoinResult(rec, a_from_b, JoinReport(True, "joined", sizes, reprojection_errors=errors, **found))


def _join_into(
    session: MappingSession,
    model_a: pycolmap.Reconstruction,
    model_b: pycolmap.Reconstruction,
    correspondences: ModelCorrespondences,
    alignment: tuple[pycolmap.Sim3d, np.ndarray],
    found: dict[str, Any],
    adjust: Literal["all", "seam"],
) -> None:
    """Fill the session's empty model with both (:func:`_assemble`), merge the Sim(3)-inlier
    points and adjust it (:func:`join_models`' ``adjust``); the focal disagreements go to ``found``."""
    rec = session.reconstruction
    a_from_b, inliers = alignment
    sizes = (model_a.num_reg_images(), model_b.num_reg_images())
    ids_a, ids_b, disagreements = _assemble(session, model_a, model_b, a_from_b)
    found["focal_disagreements"] = tuple(disagreements)
    num_merged = _merge_corresponding(session, correspondences, inliers, ids_a, ids_b)
    logger.info(
        "joining models of %d and %d images: %d 3D-3D correspondences over %d image pairs, %d Sim(3) inliers "
        "(median error %.1f %% of depth, scale %.3g), %d points merged",
        *sizes,
        len(correspondences),
        correspondences.num_image_pairs,
        found["num_inliers"],
        100 * found["sim3_residual"],
        a_from_b.scale,
        num_merged,
    )
    if adjust == "seam":
        seam = _seam_frame_ids(rec, model_a, model_b) - session.held_frame_ids
        logger.info("adjusting the seam: %d of %d images", len(seam), rec.num_reg_images())
        adjust_seam(session, seam)
    else:
        refine_globally(session, final=True)


def _seam_frame_ids(
    rec: pycolmap.Reconstruction, model_a: pycolmap.Reconstruction, model_b: pycolmap.Reconstruction
) -> set[int]:
    """Frames of the joined ``rec`` along the seam: those of the images both models hold and of
    every image observing a point seen from both sides (an image only B holds and one it does not)."""
    only_b = set(model_b.reg_image_ids()) - set(model_a.reg_image_ids())
    image_ids = set(model_a.reg_image_ids()) & set(model_b.reg_image_ids())
    for point in rec.points3D.values():
        track = {element.image_id for element in point.track.elements}
        if track & only_b and track - only_b:
            image_ids |= track
    return {rec.images[image_id].frame_id for image_id in image_ids}


def join_linked_models(
    models: Mapping[int, pycolmap.Reconstruction],
    database_cache: pycolmap.DatabaseCache,
    config: MapperConfig,
    *,
    keypoints: dict[int, np.ndarray] | None = None,
    observers: Sequence[Observer] = (),
    first_stays: bool = False,
    held_frame_ids: Collection[int] = (),
    held_camera_ids: Collection[int] = (),
    adjust: Literal["all", "seam"] = "all",
    on_attempt: Callable[[int, int, JoinResult], None] | None = None,
) -> dict[int, pycolmap.Reconstruction]:
    """Join the models (by key) that share images or verified matches, largest first, until no
    join holds: :func:`join_models` on each pair once per pair of image sets.

    A joined model takes the key of the larger of its two (of model 0 when ``first_stays``: a
    continued model keeps its place and frame); ``on_attempt(a, b, result)`` hears of every
    attempt as it ends. ``held_frame_ids`` (of model 0), ``held_camera_ids``, ``keypoints``,
    ``observers`` and ``adjust`` as for :func:`join_models`. Returns the models left, by key.
    """
    indexed = dict(models)
    held_frames = set(held_frame_ids)
    tried: set[tuple[frozenset[int], frozenset[int]]] = set()
    joined = True
    while joined:
        joined = False
        order = sorted(indexed, key=lambda k: (k != 0 or not first_stays, -indexed[k].num_reg_images(), k))
        linked = linked_models(indexed, database_cache.correspondence_graph)
        pairs = [(a, b) for x, a in enumerate(order) for b in order[x + 1 :] if (min(a, b), max(a, b)) in linked]
        for a, b in pairs:
            model_a, model_b = indexed[a], indexed[b]
            key = (frozenset(model_a.reg_image_ids()), frozenset(model_b.reg_image_ids()))
            if key in tried:
                continue
            tried.add(key)
            result = join_models(
                model_a,
                model_b,
                database_cache,
                config,
                keypoints=keypoints,
                observers=observers,
                held_frame_ids=held_frames & set(model_a.reg_frame_ids()),
                held_camera_ids=held_camera_ids,
                adjust=adjust,
            )
            if on_attempt is not None:
                on_attempt(a, b, result)
            if result.model is not None:
                logger.info("models %s and %s joined into model %s", a, b, a)
                indexed[a] = result.model
                del indexed[b]
                joined = True
                break
    return indexed


def _worse_than_apart(
    rec: pycolmap.Reconstruction,
    model_a: pycolmap.Reconstruction,
    model_b: pycolmap.Reconstruction,
    config: MapperConfig,
    own_error: float,
) -> str:
    """Why the joined model ``rec`` is worse than the two apart ("" if it is not)."""
    before = _observation_counts(model_b) | _observation_counts(model_a)
    registered = set(rec.reg_image_ids())
    lost = sorted(set(before) - registered)
    if lost:
        return f"{len(lost)} image(s) lost their registration: " + ", ".join(
            (model_a.images[i] if i in model_a.images else model_b.images[i]).name for i in lost
        )
    threshold = config.abs_pose_min_num_inliers
    for image_id, count in sorted(before.items()):
        after = rec.images[image_id].num_points3D
        if after < min(count, threshold):
            return f"image {rec.images[image_id].name!r} keeps {after} observations (< {min(count, threshold)})"
    images_b = set(model_b.reg_image_ids()) - set(model_a.reg_image_ids())
    across = sum(
        1 for point in rec.points3D.values() if len({e.image_id in images_b for e in point.track.elements}) == 2
    )
    if across < config.join_min_inliers:
        return f"{across} points seen from both models after the adjustment (< {config.join_min_inliers})"
    error = float(rec.compute_mean_reprojection_error())
    if error > _REPROJECTION_TOLERANCE * own_error:
        return f"mean reprojection error {error:.2f} px against the models' {own_error:.2f} px"
    return ""
