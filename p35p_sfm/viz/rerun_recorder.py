"""Rerun recordings of the incremental reconstruction, and of finished COLMAP models.

:class:`RerunRecorder` is an observer of the mapper's events (:mod:`p35p_sfm.events`):
it writes what happens to a `.rrd` file that the rerun viewer opens
(`rerun FILE.rrd`). :func:`record_model` turns any COLMAP model into such a
recording.

Timeline `registration`: step *k* is the state once *k* images have been
registered (counted over the whole run, also across models). A global bundle
adjustment is logged at the step of the registration before it, so each step
shows the state after that adjustment.

The entity paths and what each holds are in one table, docs/usage.md ("Rerun
recordings"; tests/test_rerun_recorder.py checks it against a recording). ``<name>`` there is
the image name, escaped as one path part with `rr.escape_entity_path_part` (see
:func:`camera_entity`).

2D positions (Pinhole, `new_image/*`) are in pixels of the downscaled image:
full-resolution pixels times `min(1, image_max_size / max(width, height))`.

A camera is logged when it is registered and re-logged only when a bundle
adjustment moved it meaningfully (see the `*_TOLERANCE` constants), so a run
over *n* images logs O(n) camera poses, not O(n²). When a new model starts
(after a `ModelFinished` event) `world/cameras` and `world/points` are
cleared. The file also holds a default blueprint: the 3D view, the newest image,
the focal and model series, the log.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np
import pycolmap
import rerun as rr
import rerun.blueprint as rrb

from ..events import BundleAdjusted, Event, ImageRegistered, ModelFinished
from ..geometry import rotation_angle_deg
from ..io import atomic_path
from ..mapper.observations import observed_xy
from .options import RerunConfig

logger = logging.getLogger(__name__)


TIMELINE = "registration"
WORLD = "world"
POINTS = "world/points"
CAMERAS = "world/cameras"
NEW_IMAGE = "new_image"
NEW_INLIERS = "new_image/inliers"
NEW_OUTLIERS = "new_image/outliers"
FOCAL = "stats/focal"
FOCAL_SIGMA = "stats/focal_sigma"
NUM_REGISTERED = "stats/num_registered_images"
NUM_POINTS = "stats/num_points3D"
MEAN_ERROR = "stats/mean_reprojection_error"
LOG = "log"

#: A camera whose rotation changed by more than this (degrees) is re-logged.
ROTATION_TOLERANCE_DEG = 0.1
#: ... or whose centre moved by more than this fraction of the median camera distance
#: to the cameras' median centre ...
POSITION_TOLERANCE = 1e-3
#: ... or whose focal length changed by more than this fraction.
FOCAL_TOLERANCE = 1e-3

_CAMERA_COLOR = (170, 170, 170)
_HIGHLIGHT_COLOR = (255, 140, 0)
_INLIER_COLOR = (40, 200, 70)
_OUTLIER_COLOR = (230, 40, 40)
_UNKNOWN_POINT_COLOR = (128, 128, 128)
_MATCH_RADIUS = rr.Radius.ui_points(3.0)
_JPEG_QUALITY = 85
#: Longest side at which images are decoded to colour the points (finer than the copies).
_COLOR_MAX_SIZE = 1024


def _resize(bgr: np.ndarray, camera: pycolmap.Camera, scale: float) -> np.ndarray:
    """``bgr`` resized to the camera's size times ``scale`` (files may differ from cameras)."""
    size = (round(camera.width * scale), round(camera.height * scale))
    if (bgr.shape[1], bgr.shape[0]) == size:
        return bgr
    return cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)


def camera_entity(image_name: str) -> str:
    """The entity path of the camera of the image called ``image_name``."""
    return f"{CAMERAS}/{rr.escape_entity_path_part(image_name)}"


def focal_entity(image_name: str) -> str:
    """The entity path of the focal-length series of the image called ``image_name``."""
    return f"{FOCAL}/{rr.escape_entity_path_part(image_name)}"


def focal_sigma_entity(image_name: str) -> str:
    """The entity path of the focal-σ series of the image called ``image_name``."""
    return f"{FOCAL_SIGMA}/{rr.escape_entity_path_part(image_name)}"


def _default_blueprint() -> rrb.Blueprint:
    # Without one the viewer opens a 2D view per camera image, unusable beyond a few images.
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=WORLD, name="model"),
            rrb.Vertical(
                rrb.Spatial2DView(origin=NEW_IMAGE, name="newest image"),
                rrb.TimeSeriesView(origin=FOCAL, name="focal length (px)"),
                rrb.TimeSeriesView(
                    origin="stats",
                    contents=[NUM_REGISTERED, NUM_POINTS, MEAN_ERROR],
                    name="model",
                ),
                rrb.TextLogView(origin=LOG, name="log"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


@dataclass(frozen=True)
class _Picture:
    """One image: decoded to colour points, and its downscaled JPEG copy for the recording."""

    image_id: int
    rgb: np.ndarray  # at ``scale`` times the camera's size
    scale: float
    jpeg: bytes


@dataclass(frozen=True)
class _LoggedCamera:
    """What was last logged for a camera, to decide whether it moved since."""

    name: str
    rotation: np.ndarray  # (3, 3), cam_from_world
    center: np.ndarray
    focal: float


class RerunRecorder:
    """Observer that writes the incremental reconstruction to a rerun recording.

    Use as a context manager (or call :meth:`close`): the ``.rrd`` file appears,
    complete, only when the recorder is closed; if the ``with`` block raises,
    no file is written.

    Args:
        config: where to write and how much to keep.
        image_dir: directory the image names are relative to; without it (or for a
            missing file) cameras are logged without their picture.
    """

    def __init__(self, config: RerunConfig, image_dir: Path | None = None) -> None:
        if config.path is None and not config.spawn:
            raise ValueError("RerunConfig needs a path or spawn=True")
        self.config = config
        self.image_dir = Path(image_dir) if image_dir is not None else None
        self._files = contextlib.ExitStack()
        self.stream = rr.RecordingStream(config.application_id)
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        if config.path is not None:
            tmp = self._files.enter_context(atomic_path(Path(config.path)))
            sinks.append(rr.FileSink(str(tmp)))
        if config.spawn:
            self.stream.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        self.stream.set_sinks(*sinks, default_blueprint=_default_blueprint())
        self.stream.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)
        self._step = 0
        self._logged: dict[int, _LoggedCamera] = {}
        self._newest: int | None = None  # image_id of the highlighted camera
        self._colors: dict[int, tuple[int, int, int]] = {}
        # The newest image, to colour the points triangulated after its event.
        self._pending_colors: _Picture | None = None
        self._new_model = False
        self._closed = False

    # -- observer -------------------------------------------------------------------------

    def __call__(self, event: Event) -> None:
        """Log one event of the mapper or of the registration."""
        if isinstance(event, ImageRegistered):
            self._on_registered(event)
        elif isinstance(event, BundleAdjusted):
            # Local adjustments move a few cameras; points wait for the next snapshot.
            moved = self._refresh_cameras(event.reconstruction)
            if event.scope == "global":
                self._log_points(event.reconstruction)
                self._log_stats(event.reconstruction)
                self.stream.log(LOG, rr.TextLog(f"global bundle adjustment: {moved} cameras moved"))
        elif isinstance(event, ModelFinished):
            rec = event.reconstruction
            self._sample_pending_colors(rec)
            self._refresh_cameras(rec)
            self._unhighlight(rec)
            self._log_points(rec)
            self._log_stats(rec)
            self._log_focal_sigmas(rec, event.focal_sigmas)
            self.stream.log(
                LOG,
                rr.TextLog(
                    f"model {event.model_index} finished: {rec.num_reg_images()} images, {rec.num_points3D()} points"
                ),
            )
            self._new_model = True
        # PointsFiltered: the next snapshot shows it; a snapshot per filter would double the file.

    def _log_focal_sigmas(self, rec: pycolmap.Reconstruction, sigmas: dict[int, float]) -> None:
        for image_id in rec.reg_image_ids():
            image = rec.images[image_id]
            if image.camera_id in sigmas:
                self.stream.log(focal_sigma_entity(image.name), rr.Scalars(sigmas[image.camera_id]))

    def _on_registered(self, event: ImageRegistered) -> None:
        rec = event.reconstruction
        self._step += 1
        self.stream.set_time(TIMELINE, sequence=self._step)
        if self._new_model:
            self.stream.log(CAMERAS, rr.Clear(recursive=True))
            self.stream.log(POINTS, rr.Clear(recursive=True))
            self._logged.clear()
            self._newest = None
            self._new_model = False
        # The previous image's new points exist by now: take their colours from it.
        self._sample_pending_colors(rec)
        self._unhighlight(rec)
        image = rec.images[event.image_id]
        picture = self._log_camera(rec, image, highlight=True, focal=event.focal_length)
        self._log_new_image(image, rec.cameras[image.camera_id], picture, event)
        if self._step % self.config.points_interval == 0:
            self._log_points(rec)
        self._log_stats(rec)
        inliers = int(np.count_nonzero(event.inlier_mask))
        self.stream.log(
            LOG,
            rr.TextLog(
                f"registered {image.name} ({event.estimator}): f = {event.focal_length:.1f} px, "
                f"{inliers}/{len(event.inlier_mask)} inliers"
            ),
        )

    # -- cameras --------------------------------------------------------------------------

    def _scale(self, camera: pycolmap.Camera) -> float:
        size = self.config.image_max_size
        return 1.0 if size == 0 else min(1.0, size / max(camera.width, camera.height))

    def _log_camera(
        self,
        rec: pycolmap.Reconstruction,
        image: pycolmap.Image,
        *,
        highlight: bool,
        focal: float | None = None,
    ) -> _Picture | None:
        """Log pose, frustum and (first time only) picture; return the picture if loaded."""
        camera = rec.cameras[image.camera_id]
        cam_from_world = image.cam_from_world()
        entity = camera_entity(image.name)
        self.stream.log(
            entity,
            rr.Transform3D(
                translation=cam_from_world.translation,
                quaternion=rr.Quaternion(xyzw=cam_from_world.rotation.quat),
                relation=rr.TransformRelation.ChildFromParent,
            ),
        )
        self._log_pinhole(camera, entity, highlight)
        first_time = image.image_id not in self._logged
        focal = camera.mean_focal_length() if focal is None else focal
        self._logged[image.image_id] = _LoggedCamera(
            image.name, cam_from_world.rotation.matrix(), image.projection_center(), focal
        )
        self.stream.log(focal_entity(image.name), rr.Scalars(focal))
        if not first_time:
            return None
        picture = self._load_picture(image, camera)
        if picture is not None:
            self._log_jpeg(f"{entity}/image", picture)
            self._sample_colors(image, picture)
        return picture

    def _log_pinhole(self, camera: pycolmap.Camera, entity: str, highlight: bool) -> None:
        scale = self._scale(camera)
        K = camera.calibration_matrix() * np.array([[scale], [scale], [1.0]])
        self.stream.log(
            f"{entity}/image",
            rr.Pinhole(
                image_from_camera=K,
                resolution=[round(camera.width * scale), round(camera.height * scale)],
                camera_xyz=rr.ViewCoordinates.RDF,
                color=_HIGHLIGHT_COLOR if highlight else _CAMERA_COLOR,
                # UI points, not scene units: COLMAP models have no fixed scale.
                line_width=rr.Radius.ui_points(3.0 if highlight else 1.0),
            ),
        )

    def _unhighlight(self, rec: pycolmap.Reconstruction) -> None:
        if self._newest in self._logged:
            camera = rec.cameras[rec.images[self._newest].camera_id]
            self._log_pinhole(camera, camera_entity(self._logged[self._newest].name), False)
        self._newest = None

    def _refresh_cameras(self, rec: pycolmap.Reconstruction) -> int:
        """Bring the logged cameras up to date with ``rec``; return how many were re-logged.

        Re-logs the cameras that moved meaningfully, logs registered ones that had no
        event of their own, and clears the ones the mapper de-registered.
        """
        registered = set(rec.reg_image_ids())
        for image_id in [i for i in self._logged if i not in registered]:
            name = self._logged.pop(image_id).name
            self.stream.log(camera_entity(name), rr.Clear(recursive=True))
        for image_id in sorted(registered - self._logged.keys()):
            self._log_camera(rec, rec.images[image_id], highlight=False)
        if not self._logged:
            return 0
        images = [rec.images[i] for i in self._logged]
        centers = np.array([im.projection_center() for im in images])
        radius = np.median(np.linalg.norm(centers - np.median(centers, axis=0), axis=1))
        moved = 0
        for image, center in zip(images, centers):
            old = self._logged[image.image_id]
            angle = rotation_angle_deg(image.cam_from_world().rotation.matrix(), old.rotation)
            focal = rec.cameras[image.camera_id].mean_focal_length()
            if (
                angle > ROTATION_TOLERANCE_DEG
                or np.linalg.norm(center - old.center) > POSITION_TOLERANCE * max(radius, 1e-12)
                or abs(focal - old.focal) > FOCAL_TOLERANCE * old.focal
            ):
                self._log_camera(rec, image, highlight=image.image_id == self._newest)
                moved += 1
        return moved

    # -- images ---------------------------------------------------------------------------

    def _load_picture(self, image: pycolmap.Image, camera: pycolmap.Camera) -> _Picture | None:
        """Decode ``image`` from the image directory; None without one or if unreadable."""
        if self.image_dir is None:
            return None
        path = self.image_dir / image.name
        if not path.is_file():
            return None
        display_scale = self._scale(camera)
        scale = max(display_scale, min(1.0, _COLOR_MAX_SIZE / max(camera.width, camera.height)))
        # Decoding at 1/2, 1/4 or 1/8 size is several times faster for large JPEGs.
        reduced = {
            1: cv2.IMREAD_COLOR,
            2: cv2.IMREAD_REDUCED_COLOR_2,
            4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8,
        }
        factor = max(f for f in reduced if f * scale <= 1.0 or f == 1)
        # COLMAP's keypoints are in the stored pixel order: do not apply EXIF rotation.
        bgr = cv2.imread(str(path), reduced[factor] | cv2.IMREAD_IGNORE_ORIENTATION)
        if bgr is None:
            logger.warning("rerun: cannot read image %s", path)
            return None
        bgr = _resize(bgr, camera, scale)
        ok, jpeg = cv2.imencode(".jpg", _resize(bgr, camera, display_scale), [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
        if not ok:
            logger.warning("rerun: cannot encode image %s", path)
            return None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        return _Picture(image.image_id, rgb, scale, jpeg.tobytes())

    def _log_jpeg(self, entity: str, picture: _Picture) -> None:
        self.stream.log(entity, rr.EncodedImage(contents=picture.jpeg, media_type="image/jpeg"))

    def _log_new_image(
        self,
        image: pycolmap.Image,
        camera: pycolmap.Camera,
        picture: _Picture | None,
        event: ImageRegistered,
    ) -> None:
        if picture is None:  # logged before (re-registered) or no file
            picture = self._load_picture(image, camera)
        if picture is not None:
            self._log_jpeg(NEW_IMAGE, picture)
            self._pending_colors = picture
        else:
            self.stream.log(NEW_IMAGE, rr.Clear(recursive=False))
        xy = np.asarray(event.points2D, dtype=np.float64).reshape(-1, 2) * self._scale(camera)
        mask = np.asarray(event.inlier_mask, dtype=bool)
        for entity, points, color in (
            (NEW_INLIERS, xy[mask], _INLIER_COLOR),
            (NEW_OUTLIERS, xy[~mask], _OUTLIER_COLOR),
        ):
            self.stream.log(entity, rr.Points2D(points, colors=color, radii=_MATCH_RADIUS))
        self._newest = image.image_id

    # -- points ---------------------------------------------------------------------------

    def _sample_colors(self, image: pycolmap.Image, picture: _Picture) -> None:
        """Remember a colour for every 3D point ``image`` observes that has none yet."""
        observations = [
            (p.point3D_id, p.xy) for p in image.get_observation_points2D() if p.point3D_id not in self._colors
        ]
        if not observations:
            return
        ids, xy = zip(*observations)
        height, width = picture.rgb.shape[:2]
        # COLMAP puts pixel centres at +0.5: flooring picks the pixel containing the point.
        cols = np.clip((np.array(xy) * picture.scale).astype(int), 0, [width - 1, height - 1])
        colors = picture.rgb[cols[:, 1], cols[:, 0]]
        self._colors.update(zip(ids, map(tuple, colors.tolist())))

    def _sample_pending_colors(self, rec: pycolmap.Reconstruction) -> None:
        picture, self._pending_colors = self._pending_colors, None
        if picture is not None and rec.exists_image(picture.image_id):
            self._sample_colors(rec.images[picture.image_id], picture)

    def _log_points(self, rec: pycolmap.Reconstruction) -> None:
        ids = np.fromiter(rec.point3D_ids(), dtype=np.int64)
        cap = self.config.max_points
        if len(ids) > cap:
            # Smallest hashes of the ids: the same points stay chosen as the model grows.
            keys = (ids.astype(np.uint64) * np.uint64(2654435761)) % np.uint64(2**32)
            ids = ids[np.argpartition(keys, cap)[:cap]]
        points = [rec.point3D(i) for i in ids.tolist()]
        xyz = np.array([p.xyz for p in points], dtype=np.float32).reshape(-1, 3)
        rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)
        # Points just triangulated by the mapper have no colour yet (black).
        black = ~rgb.any(axis=1)
        if black.any():
            rgb[black] = [self._colors.get(i, _UNKNOWN_POINT_COLOR) for i in ids[black].tolist()]
        self.stream.log(POINTS, rr.Points3D(xyz, colors=rgb, radii=rr.Radius.ui_points(2.0)))

    def _log_stats(self, rec: pycolmap.Reconstruction) -> None:
        self.stream.log(NUM_REGISTERED, rr.Scalars(rec.num_reg_images()))
        self.stream.log(NUM_POINTS, rr.Scalars(rec.num_points3D()))
        self.stream.log(MEAN_ERROR, rr.Scalars(rec.compute_mean_reprojection_error()))

    # -- lifetime -------------------------------------------------------------------------

    def close(self) -> Path | None:
        """Finish the recording and move the file into place; return its path (None if none)."""
        if not self._closed:
            self._closed = True
            self.stream.flush()
            self.stream.disconnect()
            self._files.close()
        return None if self.config.path is None else Path(self.config.path)

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self._closed = True
            self.stream.disconnect()
            # Hands the exception to atomic_path, which removes the temporary file.
            self._files.__exit__(exc_type, exc, traceback)


def record_model(
    reconstruction: pycolmap.Reconstruction,
    image_dir: Path | None,
    path: Path,
    config: RerunConfig | None = None,
) -> Path:
    """Write a recording of a finished COLMAP model to ``path`` and return it.

    Step *k* of the ``registration`` timeline adds the *k*-th registered image
    (in name order), highlighted, with its triangulated keypoints as
    ``new_image/inliers``. The whole point cloud is logged once, at step 1, and
    the ``stats/num_*`` series show the whole model. ``path`` replaces ``config.path``.
    """
    images = sorted((reconstruction.images[i] for i in reconstruction.reg_image_ids()), key=lambda im: im.name)
    # One point snapshot, not one per image: the model does not change.
    config = replace(config or RerunConfig(), path=Path(path), points_interval=len(images) + 1)
    with RerunRecorder(config, image_dir) as recorder:
        for step, image in enumerate(images, start=1):
            xy = observed_xy(image)
            recorder(
                ImageRegistered(
                    reconstruction=reconstruction,
                    image_id=image.image_id,
                    points2D=xy,
                    inlier_mask=np.ones(len(xy), dtype=bool),
                    focal_length=reconstruction.cameras[image.camera_id].mean_focal_length(),
                    estimator="model",
                )
            )
            if step == 1:
                recorder._log_points(reconstruction)  # same module: no public snapshot API needed
    return Path(path)
