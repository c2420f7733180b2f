"""Joining two models of one database into one.

Incremental mapping starts a new model where the next images cannot register (too few 2D-3D
inliers across a weak link); partitioned mapping maps clusters apart. Either way, two models of
one database may belong together. :func:`join_models` takes any two such models:

1. correspondences: the database's verified 2D-2D matches between an image of one model and an
   image of the other (and the 2D points of images both models hold) whose 2D points both models
   triangulated give 3D-3D correspondences through the models' tracks; those triangulated by one
   model only give 2D-3D ones, an image of one model seeing a point of the other
   (:func:`find_model_correspondences`);
2. a robust Sim(3) ``a_from_b`` (RANSAC over three 3D-3D correspondences with local refinement
   on both kinds; a 3D-3D error is a distance relative to the point's depth, so no threshold
   depends on the models' arbitrary scales, a 2D-3D one the reprojection error in the observing
   image: :func:`estimate_model_alignment`), which needs ``join_min_inliers`` inliers of both
   kinds holding a share of the matches;
3. one model of both: the second's frames and points moved by the Sim(3) (an image both hold
   keeps the pose and focal of the model where it observes more points; differing focal lengths
   are reported), the corresponding points merged and the 2D-3D inliers added to their tracks,
   then the global refinement of the mapper (track completion and merging by pycolmap's
   triangulator, retriangulation, adjustments with our intrinsics priors, filtering), or only the
   seam's adjustment (``adjust="seam"``: partitioned mapping's clusters, adjusted together
   afterwards);
4. kept only if no image lost its registration or fell below ``abs_pose_min_num_inliers``
   observations (unless it had fewer before), ``join_min_inliers`` points are still seen from
   both models (a wrong Sim(3) leaves the models side by side, each fitting itself), and the
   joint mean reprojection error stays within the models' own; else the models are left apart,
   with the reason in the :class:`JoinReport`.

Neither input model is modified.
"""

from __future__ import annotations

import dataclasses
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
#: A 2D-3D correspondence is a Sim(3) inlier when the point projects within this many pixels of its
#: 2D point (the registration's RANSAC threshold, ``abs_pose_max_error``).
_MAX_REPROJECTION_ERROR = 8.0
#: The joined model's mean reprojection error may exceed the larger of the models' own by this
#: factor (its cross-model observations are new and a little worse).
_REPROJECTION_TOLERANCE = 1.1
#: Share of the correspondences (by votes) a Sim(3) must explain: chance inliers among wrong
#: matches are a few of many.
_MIN_INLIER_SHARE = 0.3
_RANSAC_CONFIDENCE = 0.9999
#: 2D-3D correspondences (and P3P inliers) an image needs to be registered into the other model
#: for a Sim(3) hypothesis: three for P3P, two more to check it.
_MIN_REGISTRATION_MATCHES = 5
#: Images registered into the other model for hypotheses, and scale candidates per image.
_MAX_REGISTERED_IMAGES = 10
_MAX_SCALE_CANDIDATES = 30
_RANSAC_MAX_ITERATIONS = 2000
_LOCAL_REFINEMENTS = 3


@dataclass(frozen=True)
class CrossObservations:
    """2D-3D correspondences between two models: a 2D point of one model's image matched to a point
    that only the other model triangulated (one row each, distinct).

    Each row holds the observing image's viewing ray in its own model (centre, unit direction in
    that model's world frame, focal length for pixel errors), so that a Sim(3) is scored by the
    reprojection error of the other model's point in that image.
    """

    in_b: np.ndarray  # (N,) bool: a B image sees an A point (else an A image sees a B point)
    image_ids: np.ndarray  # (N,) the observing image
    point2D_idxs: np.ndarray  # (N,) its 2D point
    point3D_ids: np.ndarray  # (N,) uint64, the other model's point
    xyz: np.ndarray  # (N, 3) that point, in the other model's frame
    centres: np.ndarray  # (N, 3) the observing camera's centre, in its model's frame
    directions: np.ndarray  # (N, 3) unit ray of the 2D point (undistorted), in its model's frame
    focal_lengths: np.ndarray  # (N,) of the observing camera, pixels
    #: ``cam_from_world`` of each observing image in its own model, by (``in_b``, image id).
    poses: dict[tuple[bool, int], pycolmap.Rigid3d]

    def __len__(self) -> int:
        return len(self.image_ids)

    def __getitem__(self, rows: slice | np.ndarray) -> CrossObservations:
        """The observations of ``rows`` (a slice or a boolean mask), with all the poses."""
        return dataclasses.replace(
            self, **{f.name: getattr(self, f.name)[rows] for f in dataclasses.fields(self) if f.name != "poses"}
        )


@dataclass(frozen=True)
class ModelCorrespondences:
    """3D-3D correspondences between two models (one row each, distinct point pairs), and the 2D-3D
    ones (``observations``).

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
    observations: CrossObservations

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
    num_inliers: int = 0  # 3D-3D inliers of the Sim(3)
    num_2d3d_correspondences: int = 0  # a 2D point of one model's image, a point only the other triangulated
    num_2d3d_inliers: int = 0  # of the Sim(3) (reprojection error), added to the points' tracks
    inlier_share: float | None = None  # of the correspondences' votes (matches) its inliers of both kinds hold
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


def _cross_matches(
    model_a: pycolmap.Reconstruction, model_b: pycolmap.Reconstruction, graph: pycolmap.CorrespondenceGraph
) -> tuple[np.ndarray, int, int, int]:
    """Rows (point A, point B, image A, image B, 2D point A, 2D point B) of the cross-model matches
    that either model triangulated (``INVALID_POINT3D_ID`` where one did not); how many image pairs,
    matches and shared images gave them."""
    ids_a, ids_b = set(model_a.reg_image_ids()), set(model_b.reg_image_ids())
    lookups: dict[tuple[int, int], np.ndarray] = {}

    def lookup(side: int, image_id: int) -> np.ndarray:
        if (side, image_id) not in lookups:
            lookups[side, image_id] = point3D_id_lookup((model_a, model_b)[side].images[image_id])
        return lookups[side, image_id]

    invalid = np.uint64(pycolmap.INVALID_POINT3D_ID)
    rows: list[np.ndarray] = [np.zeros((0, 6), np.uint64)]
    num_matches = 0
    pairs = _cross_pairs(ids_a, ids_b, graph)
    shared = sorted(ids_a & ids_b)
    matched = [(i, j, graph.extract_matches_between_images(i, j).astype(np.int64)) for i, j in pairs]
    matched += [(i, i, np.repeat(np.arange(model_a.images[i].num_points2D()), 2).reshape(-1, 2)) for i in shared]
    for i, j, matches in matched:
        num_matches += len(matches)
        pa, pb = lookup(0, i)[matches[:, 0]], lookup(1, j)[matches[:, 1]]
        keep = (pa != invalid) | (pb != invalid)
        rows.append(
            np.stack(
                [pa[keep], pb[keep], _column(keep, i), _column(keep, j), *matches[keep].T.astype(np.uint64)], axis=1
            )
        )
    return np.concatenate(rows), len(pairs), num_matches, len(shared)


def find_model_correspondences(
    model_a: pycolmap.Reconstruction, model_b: pycolmap.Reconstruction, graph: pycolmap.CorrespondenceGraph
) -> ModelCorrespondences:
    """3D-3D and 2D-3D correspondences of two models of the database whose correspondence graph is
    ``graph``."""
    table, num_image_pairs, num_matches, num_shared = _cross_matches(model_a, model_b, graph)
    invalid = np.uint64(pycolmap.INVALID_POINT3D_ID)
    both = (table[:, 0] != invalid) & (table[:, 1] != invalid)
    observations = _cross_observations(model_a, model_b, table[~both])
    table = table[both]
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
        num_image_pairs=num_image_pairs,
        num_matches=num_matches,
        num_shared_images=num_shared,
        observations=observations,
    )


def _cross_observations(
    model_a: pycolmap.Reconstruction, model_b: pycolmap.Reconstruction, table: np.ndarray
) -> CrossObservations:
    """The one-sided rows of :func:`_cross_matches` as 2D-3D correspondences (distinct)."""
    in_b = table[:, 0] != np.uint64(pycolmap.INVALID_POINT3D_ID)  # A triangulated it: a B image sees it
    # (in B, observing image, its 2D point, the other model's point)
    rows = np.stack(
        [
            in_b,
            np.where(in_b, table[:, 3], table[:, 2]),
            np.where(in_b, table[:, 5], table[:, 4]),
            np.where(in_b, table[:, 0], table[:, 1]),
        ],
        axis=1,
    ).astype(np.uint64)
    rows = np.unique(rows, axis=0).reshape(-1, 4)
    in_b = rows[:, 0].astype(bool)
    xyz = np.zeros((len(rows), 3))
    centres, directions, focals = np.zeros((len(rows), 3)), np.zeros((len(rows), 3)), np.zeros(len(rows))
    poses = {}
    for side, (observing, other) in enumerate(((model_a, model_b), (model_b, model_a))):
        select = in_b == bool(side)
        xyz[select] = points3D_xyz(other, rows[select, 3])
        for image_id in np.unique(rows[select, 1]):
            at = select & (rows[:, 1] == image_id)
            image = observing.images[int(image_id)]
            centres[at], directions[at], focals[at] = _rays(image, rows[at, 2].astype(np.int64))
            poses[bool(side), int(image_id)] = image.cam_from_world()
    return CrossObservations(
        in_b,
        rows[:, 1].astype(np.int64),
        rows[:, 2].astype(np.int64),
        rows[:, 3],
        xyz,
        centres,
        directions,
        focals,
        poses,
    )


def _rays(image: pycolmap.Image, point2D_idxs: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Centre, unit viewing rays (world frame) of the given 2D points, and the focal length."""
    camera = image.camera
    xy = np.array([image.points2D[int(k)].xy for k in point2D_idxs]).reshape(-1, 2)
    rays = np.column_stack([np.asarray(camera.cam_from_img(xy)).reshape(-1, 2), np.ones(len(xy))])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    pose = image.cam_from_world()
    return image.projection_center(), rays @ pose.rotation.matrix(), camera.mean_focal_length()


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


def _moved_into_observing_frame(sim3: pycolmap.Sim3d, observations: CrossObservations) -> np.ndarray:
    """(N, 3) each observed point in the frame of the model whose image observes it."""
    forward, backward = sim3.matrix(), sim3.inverse().matrix()
    moved = np.empty_like(observations.xyz)
    for matrix, select in ((forward, ~observations.in_b), (backward, observations.in_b)):
        moved[select] = observations.xyz[select] @ matrix[:, :3].T + matrix[:, 3]
    return moved


def _reprojection_errors(sim3: pycolmap.Sim3d, observations: CrossObservations) -> tuple[np.ndarray, np.ndarray]:
    """Angular errors of the 2D-3D correspondences, in pixels of the observing image (inf behind
    the camera), and each moved point's nearest point on its ray."""
    offset = _moved_into_observing_frame(sim3, observations) - observations.centres
    along = np.einsum("ij,ij->i", offset, observations.directions)
    across = np.linalg.norm(offset - along[:, None] * observations.directions, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        errors = np.where(along > 0, observations.focal_lengths * across / along, np.inf)
    nearest = observations.centres + np.maximum(along, 0)[:, None] * observations.directions
    return errors, nearest


def _fit(
    correspondences: ModelCorrespondences,
    rows: np.ndarray,
    observation_rows: np.ndarray | None = None,
    sim3: pycolmap.Sim3d | None = None,
) -> pycolmap.Sim3d | None:
    """Least-squares ``a_from_b`` on the 3D-3D ``rows`` and, given the current ``sim3``, the 2D-3D
    ``observation_rows``: each point paired with the nearest point on its ray (point-to-ray
    distances are minimised by repeated fits)."""
    source, target = [correspondences.xyz_b[rows]], [correspondences.xyz_a[rows]]
    if observation_rows is not None and len(observation_rows) and sim3 is not None:
        observations = correspondences.observations
        _, nearest = _reprojection_errors(sim3, observations)
        in_b = observations.in_b[observation_rows]
        on_ray, xyz = nearest[observation_rows], observations.xyz[observation_rows]
        source += [xyz[~in_b], on_ray[in_b]]
        target += [on_ray[~in_b], xyz[in_b]]
    fitted = pycolmap.estimate_sim3d(np.concatenate(source), np.concatenate(target))
    if fitted is None or not (math.isfinite(fitted.scale) and fitted.scale > 0):
        return None
    return fitted


@dataclass(frozen=True)
class ModelAlignment:
    """A robust ``a_from_b`` and its inliers among the 3D-3D and the 2D-3D correspondences."""

    a_from_b: pycolmap.Sim3d
    inliers: np.ndarray  # (N,) bool, of the 3D-3D correspondences
    observation_inliers: np.ndarray  # (M,) bool, of the 2D-3D ones

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum() + self.observation_inliers.sum())


def _inliers(
    sim3: pycolmap.Sim3d,
    correspondences: ModelCorrespondences,
    max_relative_error: float,
    max_reprojection_error: float,
) -> ModelAlignment:
    errors, _ = _reprojection_errors(sim3, correspondences.observations)
    return ModelAlignment(
        sim3, _relative_errors(sim3, correspondences) < max_relative_error, errors < max_reprojection_error
    )


def _refined(
    found: ModelAlignment,
    correspondences: ModelCorrespondences,
    max_relative_error: float,
    max_reprojection_error: float,
) -> ModelAlignment:
    """``found`` refined on its inliers of both kinds while that keeps as many inliers."""
    for _ in range(_LOCAL_REFINEMENTS):
        refined = _fit(
            correspondences, np.flatnonzero(found.inliers), np.flatnonzero(found.observation_inliers), found.a_from_b
        )
        if refined is None:
            break
        refined_found = _inliers(refined, correspondences, max_relative_error, max_reprojection_error)
        if refined_found.num_inliers < found.num_inliers:
            break
        found = refined_found
    return found


def _registered_image_hypotheses(
    correspondences: ModelCorrespondences, max_reprojection_error: float, seed: int
) -> list[pycolmap.Sim3d]:
    """``a_from_b`` hypotheses from registering each observing image into the other model.

    An image with ``_MIN_REGISTRATION_MATCHES`` 2D-3D correspondences is registered by P3P
    (pycolmap's LO-RANSAC, the camera its own model gives it); its poses in both frames fix the
    Sim(3) but for a scale about its centre, taken from each other correspondence in turn
    (:func:`_scale_candidates`). Needs no three 3D-3D correspondences.
    """
    observations = correspondences.observations
    hypotheses = []
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.estimate_focal_length = False
    options.ransac.max_error = max_reprojection_error
    options.ransac.random_seed = seed
    by_image = {
        key: np.flatnonzero((observations.in_b == key[0]) & (observations.image_ids == key[1]))
        for key in observations.poses
    }
    # The best-seen images (a few suffice: each gives a hypothesis for every scale candidate).
    for in_b, image_id in sorted(by_image, key=lambda key: (-len(by_image[key]), key))[:_MAX_REGISTERED_IMAGES]:
        rows = by_image[in_b, image_id]
        if len(rows) < _MIN_REGISTRATION_MATCHES:
            break
        own_pose = observations.poses[in_b, image_id]
        focal = float(observations.focal_lengths[rows[0]])
        bearings = observations.directions[rows] @ own_pose.rotation.matrix().T
        # An ideal pinhole with the image's focal: the rays are undistorted already.
        camera = pycolmap.Camera.create_from_model_name(0, "SIMPLE_PINHOLE", focal, int(2 * focal), int(2 * focal))
        camera.params = [focal, focal, focal]
        pixels = focal * bearings[:, :2] / bearings[:, 2:] + focal
        answer = pycolmap.estimate_absolute_pose(pixels, observations.xyz[rows], camera, options)
        if answer is None or answer["num_inliers"] < _MIN_REGISTRATION_MATCHES:
            continue
        other_pose = answer["cam_from_world"]
        # own = c + s·M·(other − c_other): the image's centre and orientation agree in both frames.
        rotation = own_pose.rotation.matrix().T @ other_pose.rotation.matrix()
        centre, other_centre = observations.centres[rows[0]], -other_pose.rotation.matrix().T @ other_pose.translation
        for scale in _scale_candidates(correspondences, in_b, image_id, centre, other_centre, rotation, seed):
            own_from_other = pycolmap.Sim3d(
                np.column_stack([scale * rotation, centre - scale * rotation @ other_centre])
            )
            hypotheses.append(own_from_other.inverse() if in_b else own_from_other)
    return hypotheses


def _scale_candidates(
    correspondences: ModelCorrespondences,
    in_b: bool,
    image_id: int,
    centre: np.ndarray,
    other_centre: np.ndarray,
    rotation: np.ndarray,
    seed: int,
) -> np.ndarray:
    """Scales ``s`` of own = ``centre`` + s·``rotation``·(other − ``other_centre``) (own: the model
    of the registered image, B when ``in_b``), one from each correspondence: a 3D-3D one by the
    points' distances from the image's centre, a 2D-3D one of another image by the point nearest
    its ray."""
    xyz_own, xyz_other = (
        (correspondences.xyz_b, correspondences.xyz_a) if in_b else (correspondences.xyz_a, correspondences.xyz_b)
    )
    scales = [
        np.linalg.norm(xyz_own - centre, axis=1) / np.maximum(np.linalg.norm(xyz_other - other_centre, axis=1), 1e-12)
    ]
    observations = correspondences.observations
    others = (observations.image_ids != image_id) | (observations.in_b != in_b)
    ray_centres, ray_directions = observations.centres[others], observations.directions[others]
    # A point of the other model seen from the own model's images moves with s along v from the
    # centre; a point of the own model seen from the other's moves with 1 / s (the same, inverted).
    seen_from_own = observations.in_b[others] == in_b
    offsets = observations.xyz[others]
    v = np.where(
        seen_from_own[:, None],
        (offsets - other_centre) @ rotation.T,
        (offsets - centre) @ rotation,
    )
    base = np.where(seen_from_own[:, None], centre, other_centre) - ray_centres

    def across(x: np.ndarray) -> np.ndarray:  # the part of x perpendicular to each ray
        return x - np.einsum("ij,ij->i", x, ray_directions)[:, None] * ray_directions

    pv, pb = across(v), across(base)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -np.einsum("ij,ij->i", pv, pb) / np.einsum("ij,ij->i", pv, pv)
        scales.append(np.where(seen_from_own, t, 1 / t))
    candidates = np.concatenate(scales)
    candidates = candidates[np.isfinite(candidates) & (candidates > 0)]
    # Many correspondences (large overlaps): their median and a random few are enough.
    if len(candidates) > _MAX_SCALE_CANDIDATES:
        chosen = np.random.default_rng(seed).choice(candidates, _MAX_SCALE_CANDIDATES - 1, replace=False)
        candidates = np.append(chosen, np.median(candidates))
    return candidates


def estimate_model_alignment(
    correspondences: ModelCorrespondences,
    max_relative_error: float = _MAX_RELATIVE_ERROR,
    max_reprojection_error: float = _MAX_REPROJECTION_ERROR,
    seed: int = 0,
) -> ModelAlignment | None:
    """Robust ``a_from_b`` from 3D-3D and 2D-3D correspondences; None below 3 inliers.

    RANSAC over minimal samples of three 3D-3D correspondences, and the hypotheses of the images
    one model's 2D-3D correspondences register into the other (:func:`_registered_image_hypotheses`);
    each better model (more inliers of both kinds) refined on its inliers (least squares, 2D-3D
    ones by their point-to-ray distance, ``_LOCAL_REFINEMENTS`` times). A 3D-3D inlier lies
    within ``max_relative_error`` of its depth (:func:`_relative_errors`), a scale-free test; a
    2D-3D inlier projects within ``max_reprojection_error`` pixels of its 2D point.
    """
    best: ModelAlignment | None = None
    best_count = 2
    for sim3 in _registered_image_hypotheses(correspondences, max_reprojection_error, seed):
        found = _inliers(sim3, correspondences, max_relative_error, max_reprojection_error)
        if found.num_inliers > best_count:
            found = _refined(found, correspondences, max_relative_error, max_reprojection_error)
            best, best_count = found, found.num_inliers
    n = len(correspondences)
    rng = np.random.default_rng(seed)
    iterations, k = (_RANSAC_MAX_ITERATIONS if n >= 3 else 0), 0
    while k < iterations:
        k += 1
        sim3 = _fit(correspondences, rng.choice(n, 3, replace=False))
        if sim3 is None:
            continue
        found = _inliers(sim3, correspondences, max_relative_error, max_reprojection_error)
        if found.num_inliers <= best_count:
            continue
        found = _refined(found, correspondences, max_relative_error, max_reprojection_error)
        best, best_count = found, found.num_inliers
        # Samples are drawn from the 3D-3D correspondences: their inlier ratio sets the iterations.
        ratio = found.inliers.sum() / n
        if ratio >= 1:
            break
        if ratio > 0:
            iterations = min(
                _RANSAC_MAX_ITERATIONS, math.ceil(math.log(1 - _RANSAC_CONFIDENCE) / math.log(1 - ratio**3))
            )
    return best


def _copy_pose(rec: pycolmap.Reconstruction, source: pycolmap.Reconstruction, frame_id: int, pose) -> None:
    frame = rec.frames[frame_id]
    for data_id in source.frames[frame_id].image_ids:
        camera_id = source.images[data_id.id].camera_id
        rec.cameras[camera_id].params = source.cameras[camera_id].params
    frame.rig_from_world = pose


def _repose_shared_frames(session: MappingSession, frame_ids: Collection[int]) -> None:
    """Pose again, from the points it observes in the joined model, each single-image frame of
    ``frame_ids`` (frames both models hold that took their pose from B): A's points came first,
    and the Sim(3) need not fit B's pose of it among them to a pixel (over a long overlap, such
    an image kept 12–18 of its observations after the seam's adjustment, and the join was
    refused). The pose stays where a robust estimate from at least ``abs_pose_min_num_inliers``
    correspondences does not hold."""
    rec, config = session.reconstruction, session.config
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = config.abs_pose_max_error
    for frame_id in sorted(frame_ids):
        frame = rec.frames[frame_id]
        data_ids = list(frame.image_ids)
        if len(data_ids) != 1:
            continue
        image = rec.images[data_ids[0].id]
        observed = [point for point in image.points2D if point.has_point3D()]
        if len(observed) < config.abs_pose_min_num_inliers:
            continue
        points2D = np.array([point.xy for point in observed])
        points3D = np.array([rec.points3D[point.point3D_id].xyz for point in observed])
        estimate = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, image.camera, options)
        if estimate is not None and estimate["num_inliers"] >= config.abs_pose_min_num_inliers:
            frame.rig_from_world = estimate["cam_from_world"]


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
) -> tuple[dict[int, int], dict[int, int], list[dict[str, Any]], set[int]]:
    """Fill the session's (empty, loaded) model with A and the moved B: new point ids of A's and
    B's, the focal disagreements of the images both hold, and the frames both hold that took
    their pose from B.

    A frame both models hold takes its pose and cameras from the model where its images observe
    more points (A's on a tie, and for frames the session holds); B's observations of 2D points A already observes are left out
    (the track merging joins what belongs together).
    """
    rec = session.reconstruction
    manager = session.observation_manager
    frames_a = set(model_a.reg_frame_ids())
    frames_b = set(model_b.reg_frame_ids())
    disagreements: list[dict[str, Any]] = []
    shared_from_b: set[int] = set()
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
                shared_from_b.add(frame_id)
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
    return new_ids[0], new_ids[1], disagreements, shared_from_b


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


def _add_observations(
    session: MappingSession,
    observations: CrossObservations,
    inliers: np.ndarray,
    ids_a: dict[int, int],
    ids_b: dict[int, int],
) -> int:
    """Add the Sim(3)-inlier 2D-3D correspondences to their points' tracks (a 2D point once, a
    point once per image): the tracks completion would add them only within its tighter
    threshold, and they tie the models together in the first adjustment. How many."""
    rec = session.reconstruction
    manager = session.observation_manager
    count = 0
    for row in np.flatnonzero(inliers):
        point3D_id = (ids_a if observations.in_b[row] else ids_b).get(int(observations.point3D_ids[row]))
        image_id, point2D_idx = int(observations.image_ids[row]), int(observations.point2D_idxs[row])
        if point3D_id is None or point3D_id not in rec.points3D:
            continue
        if rec.images[image_id].points2D[point2D_idx].has_point3D():
            continue
        if any(e.image_id == image_id for e in rec.points3D[point3D_id].track.elements):
            continue
        manager.add_observation(point3D_id, pycolmap.TrackElement(image_id, point2D_idx))
        count += 1
    return count


def _observation_counts(model: pycolmap.Reconstruction) -> dict[int, int]:
    return {i: model.images[i].num_points3D for i in model.reg_image_ids()}


def _checked_alignment(
    correspondences: ModelCorrespondences, config: MapperConfig, found: dict[str, Any]
) -> tuple[ModelAlignment | None, str]:
    """The robust Sim(3) when it holds, else None and why.

    It needs ``join_min_inliers`` inliers of both kinds, holding ``_MIN_INLIER_SHARE`` of the
    votes (a 3D-3D correspondence's matches, one for a 2D-3D one). Adds what it measured to
    ``found`` (inliers, their share, residual, scale).
    """
    total = len(correspondences) + len(correspondences.observations)
    if total < config.join_min_inliers:
        return None, (
            f"{len(correspondences)} 3D-3D and {len(correspondences.observations)} 2D-3D correspondences "
            f"(< {config.join_min_inliers})"
        )
    alignment = estimate_model_alignment(
        correspondences, max_reprojection_error=config.abs_pose_max_error, seed=config.seed
    )
    if alignment is not None:
        found["num_inliers"] = int(alignment.inliers.sum())
        found["num_2d3d_inliers"] = int(alignment.observation_inliers.sum())
    if alignment is None or alignment.num_inliers < config.join_min_inliers:
        count = 0 if alignment is None else alignment.num_inliers
        return None, f"{count} Sim(3) inliers (< {config.join_min_inliers})"
    votes = correspondences.votes[alignment.inliers].sum() + found["num_2d3d_inliers"]
    found["inlier_share"] = float(votes / (correspondences.votes.sum() + len(correspondences.observations)))
    if found["inlier_share"] < _MIN_INLIER_SHARE:
        share = 100 * found["inlier_share"]
        return None, f"Sim(3) inliers hold {share:.0f} % of the matches (< {100 * _MIN_INLIER_SHARE:.0f} %)"
    residuals = _relative_errors(alignment.a_from_b, correspondences)[alignment.inliers]
    found["sim3_residual"] = float(np.median(residuals)) if len(residuals) else None
    found["sim3_scale"] = float(alignment.a_from_b.scale)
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
    if adjust == "seam":
        # Clusters share images: their 3D-3D correspondences fix the Sim(3). The 2D-3D ones would
        # pull it by the shared images' own errors, which a seam's adjustment (interiors held)
        # cannot take back.
        correspondences = dataclasses.replace(correspondences, observations=correspondences.observations[:0])
    found: dict[str, Any] = {
        "num_shared_images": correspondences.num_shared_images,
        "num_image_pairs": correspondences.num_image_pairs,
        "num_matches": correspondences.num_matches,
        "num_correspondences": len(correspondences),
        "num_2d3d_correspondences": len(correspondences.observations),
    }
    alignment, reason = _checked_alignment(correspondences, config, found)
    if alignment is None:
        return apart(reason, **found)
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
    return JoinResult(rec, alignment.a_from_b, JoinReport(True, "joined", sizes, reprojection_errors=errors, **found))


def _join_into(
    session: MappingSession,
    model_a: pycolmap.Reconstruction,
    model_b: pycolmap.Reconstruction,
    correspondences: ModelCorrespondences,
    alignment: ModelAlignment,
    found: dict[str, Any],
    adjust: Literal["all", "seam"],
) -> None:
    """Fill the session's empty model with both (:func:`_assemble`), add the 2D-3D inliers to their
    points' tracks, merge the 3D-3D inlier pairs and adjust it (:func:`join_models`' ``adjust``);
    the focal disagreements go to ``found`` (what the alignment measured)."""
    rec = session.reconstruction
    ids_a, ids_b, disagreements, shared_from_b = _assemble(session, model_a, model_b, alignment.a_from_b)
    found["focal_disagreements"] = tuple(disagreements)
    _repose_shared_frames(session, shared_from_b)
    # Observations first: merging changes the points' ids. Not for a seam's adjustment: those of
    # the models' interiors would stay where the Sim(3) put them (the global refinement that
    # follows partitioned mapping's joins completes the tracks).
    num_added = 0
    if adjust == "all":
        num_added = _add_observations(
            session, correspondences.observations, alignment.observation_inliers, ids_a, ids_b
        )
    num_merged = _merge_corresponding(session, correspondences, alignment.inliers, ids_a, ids_b)
    logger.info(
        "joining models of %d and %d images: %d 3D-3D and %d 2D-3D correspondences over %d image pairs, "
        "%d + %d Sim(3) inliers (median 3D-3D error %s of depth, scale %.3g), %d points merged, %d observations added",
        model_a.num_reg_images(),
        model_b.num_reg_images(),
        len(correspondences),
        len(correspondences.observations),
        correspondences.num_image_pairs,
        found["num_inliers"],
        found["num_2d3d_inliers"],
        "-" if found["sim3_residual"] is None else f"{100 * found['sim3_residual']:.1f} %",
        alignment.a_from_b.scale,
        num_merged,
        num_added,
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
