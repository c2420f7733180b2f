"""Incremental structure from motion with P3.5P registration of images of unknown focal.

The loop is ours; the pieces are pycolmap's: ``DatabaseCache`` and
``IncrementalMapper`` (initial pair, next-best-view order, triangulation,
track completion, retriangulation, point filtering), its
``ObservationManager`` and ``IncrementalTriangulator``, and the Ceres bundle
adjuster. What we replace is registration: an image whose focal length is not
trusted is registered by :func:`p35p_sfm.geometry.estimate_pose_focal`
(LO-RANSAC around Wu's P3.5P, which, unlike P4Pf, also works on planar
scenes); an image with a trusted focal goes through pycolmap's calibrated
absolute pose estimator. The initial pair's untrusted focal lengths are
found before it is triangulated (:func:`calibrate_initial_pair`): a structure
built on the default guess would be too distorted for the next images to
register into it.

The modules follow COLMAP's split of the steps (``sfm/incremental_mapper``) from
the loop (``controllers/incremental_pipeline``); each imports only those listed before it:

- :mod:`.options`: :class:`MapperConfig` and its translation to pycolmap's options;
- :mod:`.session`: :class:`MappingSession`, one model under construction;
- :mod:`.registration`: registering the next image (:func:`register_image`);
- :mod:`.priors`: intrinsics priors and bounds added to pycolmap's bundle adjustment problem;
- :mod:`.uncertainty`: σ of each focal length from the final adjustment's covariance;
- :mod:`.bundle`: local and global bundle adjustment, frame filtering;
- :mod:`.observations`: bulk reads of a model's observations;
- :mod:`.initial_pair`: the initial pair's focal lengths and its registration;
- :mod:`.merge`: two models of one database joined into one (:func:`join_models`), and the
  models of one database joined while any join holds (:func:`join_linked_models`);
- :mod:`.pipeline`: the loop, one model after another (:func:`run_mapper`), and the merge of
  models mapped apart (:func:`merge_models`: partitioned mapping's clusters).

The steps the ``register`` feature reuses on an existing model are :func:`register_image`,
:func:`adjust_local_bundle` and :func:`adjust_given_model`, all working on a
:class:`MappingSession`.
"""

from .bundle import LocalBundleReport, adjust_given_model, adjust_global_bundle, adjust_local_bundle, refine_globally
from .initial_pair import calibrate_initial_pair
from .merge import JoinReport, JoinResult, join_linked_models, join_models
from .options import EXIF_FOCAL_MODES, ExifFocal, MapperConfig
from .pipeline import MergeReport, merge_models, retry_images, run_mapper
from .registration import RegistrationResult, find_2d3d_correspondences, register_image
from .session import MappingSession, read_keypoints
from .uncertainty import FocalReport, focal_sigmas

__all__ = [
    "EXIF_FOCAL_MODES",
    "ExifFocal",
    "FocalReport",
    "JoinReport",
    "JoinResult",
    "LocalBundleReport",
    "MapperConfig",
    "MappingSession",
    "MergeReport",
    "RegistrationResult",
    "adjust_global_bundle",
    "adjust_given_model",
    "adjust_local_bundle",
    "calibrate_initial_pair",
    "find_2d3d_correspondences",
    "focal_sigmas",
    "join_linked_models",
    "join_models",
    "merge_models",
    "read_keypoints",
    "refine_globally",
    "register_image",
    "retry_images",
    "run_mapper",
]
