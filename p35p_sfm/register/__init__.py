"""Register new photos of unknown focal length into an existing model: ``p35p-sfm register``.

The model (ours or COLMAP's) is never modified: a copy is extended. Steps:

1. A working database is built from the model: its cameras, rigs, frames and registered
   images under their own ids, each image's keypoints exactly its 2D points (so the model's
   tracks index them). Descriptors come from the model's database when it holds the same
   keypoints; otherwise SIFT is run on the model images and each new keypoint lends its
   descriptor to the model 2D point it falls on (within ``association_max_error``).
2. The new images are imported with a camera of their own and get SIFT features.
3. Each new image is matched (with geometric verification) against candidate model images:
   all of them for small models, the most similar ones by retrieval for large ones
   (a ``pycolmap.VisualIndex`` trained on the model's own descriptors).
4. The mapper's registration step (:func:`p35p_sfm.mapper.register_image`) finds the 2D-3D
   correspondences through the model's tracks and estimates pose and focal with P3.5P
   LO-RANSAC; then new points are triangulated and an optional local bundle adjustment runs.

An image that does not belong (another scene, too few inliers) is reported as not registered
and never enters the model.
"""

from .options import RegisterConfig
from .pipeline import expand_images, register_images, register_into, write_outputs
from .results import ImageResult, RegisterResult

__all__ = [
    "ImageResult",
    "RegisterConfig",
    "RegisterResult",
    "expand_images",
    "register_images",
    "register_into",
    "write_outputs",
]
