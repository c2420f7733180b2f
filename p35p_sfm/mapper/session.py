"""One model under construction: pycolmap's ``IncrementalMapper`` around it, plus our bookkeeping."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pycolmap

from ..events import Observer, notify
from .observations import points2D_xy
from .options import MapperConfig, incremental_mapper_options, triangulator_options


class MappingSession:
    """One model under construction: pycolmap's mapper around it plus our own bookkeeping.

    ``IncrementalMapper`` owns the reconstruction's observation manager and
    triangulator between :meth:`begin_model` and :meth:`end_model`. One
    mapper serves several models in a row (it remembers which initial pairs
    failed), so a session is reused after :meth:`end_model`.
    """

    def __init__(
        self,
        database_cache: pycolmap.DatabaseCache,
        config: MapperConfig,
        observers: Sequence[Observer] = (),
        keypoints: dict[int, np.ndarray] | None = None,
    ) -> None:
        """``keypoints``: (N, 2) pixel positions per image id (:func:`read_keypoints`), read from
        the model's images when absent."""
        self.database_cache = database_cache
        self.config = config
        self.observers = tuple(observers)
        self.mapper = pycolmap.IncrementalMapper(database_cache)
        self.mapper_options = incremental_mapper_options(config)
        self.triangulation_options = triangulator_options(config)
        self._reconstruction: pycolmap.Reconstruction | None = None
        self._keypoints: dict[int, np.ndarray] = dict(keypoints or {})
        #: Frames registered by the mapper itself (the initial pair), which its counters know.
        self.mapper_frame_ids: set[int] = set()
        #: How often the initial-pair requirements have been relaxed.
        self.init_relaxations = 0
        #: Planar initial pairs passed over, not yet tried: the last resort (image ids, pose).
        self.planar_pairs: list[tuple[int, int, pycolmap.Rigid3d]] = []
        #: σ_f / f of the focal each P3.5P-registered image got (or its last re-estimate).
        self.focal_sigma_ratio: dict[int, float] = {}
        #: Well-seen observations (``revisit_focals``) of each image at its last focal re-estimate.
        self.focal_evidence: dict[int, int] = {}
        #: Two-view models (F, H, inliers) of the initial pairs looked at, per (image1, image2).
        self.two_view_models: dict[tuple[int, int], object] = {}
        #: Cameras every adjustment keeps fixed (``register``: the given model's, unless refined).
        self.held_camera_ids: set[int] = set()
        #: Frames whose poses every local adjustment keeps fixed (``register``: the given model's).
        self.held_frame_ids: set[int] = set()
        #: Structure-less registrations that failed: (image, the registered images then). Kept
        #: across the model's restarts, which grow the same images again (each attempt costs ~1 s).
        self.structure_less_failed: set[tuple[int, frozenset[int]]] = set()

    # -- model lifetime
    def begin_model(self, reconstruction: pycolmap.Reconstruction) -> None:
        """Attach ``reconstruction`` (empty, or an existing model) and load the database into it."""
        self.mapper.begin_reconstruction(reconstruction)
        self._reconstruction = reconstruction
        self.focal_sigma_ratio = {}
        self.focal_evidence = {}

    def end_model(self, discard: bool = False) -> None:
        """Detach the current model; ``discard=True`` de-registers all its frames first."""
        if discard:
            # The mapper's end_reconstruction(discard=True) decrements its private counters
            # for every registered frame; frames registered from outside it were never
            # counted, so those are de-registered here first.
            rec = self.reconstruction
            for frame_id in list(rec.reg_frame_ids()):
                if frame_id not in self.mapper_frame_ids:
                    self.observation_manager.deregister_frame(frame_id)
        self.mapper.end_reconstruction(discard)
        self._reconstruction = None
        self.mapper_frame_ids = set()

    def weak_focal_camera_ids(self) -> set[int]:
        """Cameras of images whose focal is not yet sure (σ_f / f above ``config.focal_weak_sigma_ratio``)."""
        rec = self.reconstruction
        limit = self.config.focal_weak_sigma_ratio
        return {
            rec.images[i].camera_id for i, sigma in self.focal_sigma_ratio.items() if sigma > limit and i in rec.images
        }

    def intrinsics_held_camera_ids(self) -> set[int]:
        """Cameras whose intrinsics no adjustment may change now: weak focal lengths until a
        re-estimate confirms them, and the cameras the session holds (``held_camera_ids``)."""
        return self.weak_focal_camera_ids() | self.held_camera_ids

    # -- views of pycolmap's state
    @property
    def reconstruction(self) -> pycolmap.Reconstruction:
        if self._reconstruction is None:
            raise RuntimeError("no model attached: call begin_model first")
        return self._reconstruction

    @property
    def observation_manager(self) -> pycolmap.ObservationManager:
        return self.mapper.observation_manager

    @property
    def triangulator(self) -> pycolmap.IncrementalTriangulator:
        return self.mapper.triangulator

    @property
    def correspondence_graph(self) -> pycolmap.CorrespondenceGraph:
        return self.database_cache.correspondence_graph

    def keypoints(self, image_id: int) -> np.ndarray:
        """(N, 2) pixel positions of an image's 2D points (fixed for the run, so cached).

        Read from the database when the session was given them (one array per image),
        else from the model's image, one 2D point at a time (slower).
        """
        xy = self._keypoints.get(image_id)
        if xy is None:
            xy = points2D_xy(self.reconstruction.images[image_id])
            self._keypoints[image_id] = xy
        return xy

    def notify(self, event) -> None:
        notify(self.observers, event)


def read_keypoints(database: pycolmap.Database, cache: pycolmap.DatabaseCache) -> dict[int, np.ndarray]:
    """(N, 2) keypoint positions of every image in ``cache``, as its 2D points hold them."""
    return {image_id: database.read_keypoints(image_id)[:, :2].astype(np.float64) for image_id in cache.images}


def image_not_of_database(cache: pycolmap.DatabaseCache, *models: pycolmap.Reconstruction) -> str | None:
    """Why the models are not of the database of ``cache`` (a registered image whose id is not
    the database's, or names another image there), or None: ids must agree to continue or join."""
    for model in models:
        for image_id in model.reg_image_ids():
            name = model.images[image_id].name
            if not cache.exists_image(image_id) or cache.image(image_id).name != name:
                return f"image {name!r} is not the database's image {image_id}"
    return None
