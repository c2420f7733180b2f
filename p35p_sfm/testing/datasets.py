"""The public scenes the tests and benchmarks run on, and the cropped and zoomed variants made from them.

The scenes are not part of the project: they are looked for in the datasets folder,
``$P35P_DATA`` if set, else ``../shared/datasets`` beside the source checkout (see
:func:`data_root`). Three are used:

- ``fountain-P11`` (:data:`FOUNTAIN`): ``images/`` without EXIF and the Strecha ground truth
  in ``gt_dense_cameras/`` (metres; read by :func:`p35p_sfm.evaluate.load_ground_truth`).
- ``lund-door`` (:data:`LUND_DOOR`): ``images/`` with EXIF focal lengths and a reference COLMAP
  text model in ``colmap_ground_truth/`` (a reconstruction, of arbitrary scale).
- ``sacre-coeur`` (:data:`SACRE_COEUR`): ``images/``, ten internet photos without EXIF, each with
  its own focal length; no ground truth.

The *cropped variant* of fountain-P11 (:func:`write_cropped_images`, :func:`crop_ground_truth`)
has its odd-numbered images centre-cropped to half size: their focal length in pixels is
unchanged, so the default focal guess 1.2·max(w, h) is 0.67× the truth for the crops and 1.34×
for the full images, off by 2× between the two. The *zoomed variant* of lund-door
(``zoom=True``) has every image's centre window resampled to the full size, as a digital zoom
with the EXIF stripped: at a fraction of 0.3 the guess is 0.29× the truth for every image.

The *mixed* and *far* variants (:func:`write_warped_images`) imitate photos from the internet,
with exact ground truth. In the mixed variant (:func:`mixed_warps`) every image is zoomed about
its centre by its own factor (log-uniform in 1–3×) and given its own radial distortion (k1 in
[−0.1, 0.05], SIMPLE_RADIAL on the zoomed focal); in the far variant (:func:`far_warps`) two or
three images become narrow central crops at full size (distant views with a focal length 3–5×
the guess), the others stay. In the distant variant (:func:`distant_warps`) two or three
images are zoomed 2–4× about the centre onto a distant, nearly planar part of the scene, with
k1 drawn on the zoomed focal and a principal point offset as a real camera's (±1 % of the
width), moved by the zoom. All are drawn from a seed. The original's own distortion
(lund-door's k = −0.034) is removed in the same resampling: a warped image's camera has exactly
the drawn k1 (the far crops keep the original's k1, so their pixels are a plain crop).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..features import FeaturesConfig, extract_features
from ..io import atomic_path
from ..matching import MatchingConfig, match_features

DATA_ENV = "P35P_DATA"
"""Environment variable naming the datasets folder."""

FOUNTAIN = "fountain-P11"
LUND_DOOR = "lund-door"
SACRE_COEUR = "sacre-coeur"


def data_root(checkout: Path) -> Path:
    """The datasets folder: ``$P35P_DATA`` if set, else ``../shared/datasets`` beside ``checkout``.

    ``checkout`` is the source checkout the caller (a test or benchmark) lives in; it cannot be
    derived from this module, which is usually installed elsewhere. The folder is not checked
    to exist.
    """
    return Path(os.environ.get(DATA_ENV, Path(checkout).resolve().parent / "shared" / "datasets"))


def find_scene(name: str, root: Path, *, require: Sequence[str] = ("images",)) -> Path | None:
    """The folder of scene ``name`` in the datasets folder ``root``, or None when absent.

    Args:
        name: the scene's folder name, e.g. :data:`FOUNTAIN`.
        require: entries of the scene folder that must be directories for it to count as found
            (by default ``images``; empty: the scene folder itself must be one).
        root: the datasets folder.
    """
    folder = Path(root) / name
    if not folder.is_dir() or not all((folder / entry).is_dir() for entry in require):
        return None
    return folder


# --------------------------------------------------------------------------- cropped and zoomed variants


def is_cropped(name: str) -> bool:
    """The images of the cropped variant that are cropped: the odd-numbered ones (0001, 0003, ...)."""
    return int(Path(name).stem) % 2 == 1


def crop_window(width: int, height: int, fraction: float = 0.5) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the centred crop of ``fraction`` of each side of a ``width``×``height`` image."""
    w, h = int(width * fraction), int(height * fraction)
    if not (0 < fraction <= 1 and w > 0 and h > 0):
        raise ValueError(f"crop fraction must be in (0, 1] and leave a pixel of {width}×{height}, got {fraction}")
    return int(width * (1 - fraction) / 2), int(height * (1 - fraction) / 2), w, h


#: File endings :func:`write_cropped_images` takes for images (compared in lower case).
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def write_cropped_images(
    source: Path,
    target: Path,
    crop: Callable[[str], bool] = is_cropped,
    *,
    fraction: float = 0.5,
    zoom: bool = False,
) -> list[str]:
    """Copy the images in ``source`` to ``target``, centre-cropping those ``crop`` selects.

    A crop keeps ``fraction`` of each side (:func:`crop_window`); with ``zoom`` it is resampled
    (bicubic) back to the image's size, as a camera's digital zoom by ``1 / fraction`` would
    make it. Images are the files ending in .jpg, .jpeg or .png in any letter case. Crops
    keep their name and so their format (JPEG at quality 95) but no EXIF; the other images
    are copied byte for byte. Each file is written atomically (:mod:`p35p_sfm.io`), replacing
    one of the same name. Returns the names of the cropped images.
    """

    def cropped(picture: np.ndarray) -> np.ndarray:
        height, width = picture.shape[:2]
        x0, y0, w, h = crop_window(width, height, fraction)
        picture = picture[y0 : y0 + h, x0 : x0 + w]
        if zoom:
            picture = cv2.resize(picture, (width, height), interpolation=cv2.INTER_CUBIC)
        return picture

    return _rewrite_images(source, target, lambda name: cropped if crop(name) else None)


def _rewrite_images(
    source: Path, target: Path, change: Callable[[str], Callable[[np.ndarray], np.ndarray] | None]
) -> list[str]:
    """Copy the images of ``source`` to ``target``, passing the pixels of some through a function.

    ``change(name)`` is None for an image to copy byte for byte, else the function making the
    new picture from the old one (BGR, as read by OpenCV); that picture is written afresh under
    the same name and format (JPEG at quality 95, PNG lossless), so without EXIF. Images are the
    files ending in one of :data:`IMAGE_SUFFIXES` in any letter case; each is written
    atomically. Returns the names of the changed images, sorted. PNG is written through zlib:
    see the import-order note in ``../shared/notes/ecosystem-facts.md`` (JPEG is not affected).
    """
    if Path(target).resolve() == Path(source).resolve():
        raise ValueError(f"{target}: the images are written beside their originals, never over them")
    target.mkdir(parents=True, exist_ok=True)
    changed = []
    images = (path for path in source.iterdir() if path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES)
    for path in sorted(images):
        function = change(path.name)
        with atomic_path(target / path.name) as tmp:
            if function is None:
                shutil.copyfile(path, tmp)
                continue
            picture = cv2.imread(str(path))
            if picture is None:
                raise RuntimeError(f"cannot read {path}")
            picture = function(picture)
            quality = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else []
            if not cv2.imwrite(str(tmp), picture, quality):
                raise RuntimeError(f"cannot write {target / path.name}")
        changed.append(path.name)
    return changed


def crop_ground_truth(
    truth: pycolmap.Reconstruction, names: Sequence[str], *, fraction: float = 0.5, zoom: bool = False
) -> pycolmap.Reconstruction:
    """Ground truth of images that :func:`write_cropped_images` cropped, as a copy of ``truth``.

    Poses stay. A crop has the window's size, the same focal length and the principal point
    moved with the window; a zoomed crop keeps the image's size, and its focal length and
    principal point (in the window) scale by the resampling, ``width / w`` across and
    ``height / h`` down (a single focal length by their mean; distortion, in normalised
    coordinates, is unchanged). ``truth`` is left as it is.
    """
    truth = pycolmap.Reconstruction(truth)
    images = [truth.find_image_with_name(name) for name in names]
    if None in images:
        raise ValueError(f"not in the ground truth: {[n for n, i in zip(names, images) if i is None]}")
    camera_ids = {image.camera_id for image in images}
    cropped = set(names)
    shared = [i.name for i in truth.images.values() if i.camera_id in camera_ids and i.name not in cropped]
    if shared:
        raise ValueError(f"images {shared} share a camera with cropped ones: give them the same crop")
    for camera_id in camera_ids:  # a camera shared by several cropped images changes once
        camera = truth.cameras[camera_id]
        x0, y0, w, h = crop_window(camera.width, camera.height, fraction)
        scale_x, scale_y = (camera.width / w, camera.height / h) if zoom else (1.0, 1.0)
        params = np.array(camera.params, dtype=np.float64)
        focal_idxs = list(camera.focal_length_idxs())
        params[focal_idxs] *= (scale_x, scale_y) if len(focal_idxs) == 2 else (scale_x + scale_y) / 2
        cx, cy = camera.principal_point_idxs()
        params[cx], params[cy] = (params[cx] - x0) * scale_x, (params[cy] - y0) * scale_y
        if not zoom:
            camera.width, camera.height = w, h
        camera.params = params
    return truth


# --------------------------------------------------------------------------- mixed and far variants

#: Mixed variant: each image's digital zoom is drawn log-uniformly from this range ...
MIXED_ZOOM = (1.0, 3.0)
#: ... and its radial term k1 (SIMPLE_RADIAL, on the zoomed focal length) uniformly from this one.
MIXED_K1 = (-0.1, 0.05)
#: Far variant: how many images become distant views (inclusive range) ...
FAR_COUNT = (2, 3)
#: ... and their focal length, as a multiple of the default guess 1.2·max(w, h) (log-uniform).
FAR_FOCAL = (3.0, 5.0)
#: Distant variant: how many images become zoomed distant views (inclusive range), their zoom
#: (log-uniform), their k1 on the zoomed focal (uniform) ...
DISTANT_COUNT = (2, 3)
DISTANT_ZOOM = (2.0, 4.0)
DISTANT_K1 = (-0.08, 0.04)
#: ... and the camera's principal point offset from the centre before the zoom, per axis
#: (uniform, share of the image width: tens of pixels at 3000 px, as a real camera's).
DISTANT_PRINCIPAL_OFFSET = 0.01


@dataclass(frozen=True)
class Warp:
    """How one image of a mixed or far variant is made from the original (see :func:`warp_image`).

    ``zoom``: digital zoom about the image centre (the focal length grows by it, the principal
    point moves away from the centre by it); ``k1``: the warped image's radial term, SIMPLE_RADIAL
    convention x_d = x_u (1 + k1 r²), r in normalised coordinates of the zoomed camera.
    """

    zoom: float
    k1: float
    #: The camera's principal point offset (pixels of the original, x and y) before the zoom moves it.
    principal_offset: tuple[float, float] = (0.0, 0.0)


def warped_camera(camera: pycolmap.Camera, warp: Warp, camera_id: int | None = None) -> pycolmap.Camera:
    """The SIMPLE_RADIAL camera of an image of ``camera`` warped by ``warp`` (same size).

    Its focal length is ``warp.zoom`` times the mean of the original's (a PINHOLE original with
    fx ≠ fy is resampled to square pixels: :func:`warp_image` maps through both), its principal
    point the original's plus ``warp.principal_offset`` moved away from the image centre
    (w/2, h/2) by the zoom, and its radial term ``warp.k1``: the original's distortion, if any,
    is not kept but replaced.
    """
    zoom = warp.zoom
    if not zoom > 0:
        raise ValueError(f"zoom must be positive, got {zoom}")
    cx = camera.principal_point_x + warp.principal_offset[0]
    cy = camera.principal_point_y + warp.principal_offset[1]
    width, height = camera.width, camera.height
    params = [
        zoom * camera.mean_focal_length(),
        (cx - width / 2) * zoom + width / 2,
        (cy - height / 2) * zoom + height / 2,
        warp.k1,
    ]
    return pycolmap.Camera(
        camera_id=camera.camera_id if camera_id is None else camera_id,
        model="SIMPLE_RADIAL",
        width=width,
        height=height,
        params=params,
    )


def undistort_radial(distorted: np.ndarray, k1: float, iterations: int = 10) -> np.ndarray:
    """Normalised points x_u with x_u (1 + k1 |x_u|²) = ``distorted`` (N×2), by Newton on the radius.

    Solves r + k1 r³ = r_d from r = r_d; ``ValueError`` where the radius lies beyond the
    polynomial's turning point (k1 < 0 and r_d ≥ 2 / (3 √(−3 k1))), where no undistorted point
    maps there. Converges to rounding error in a few steps for |k1| r² ≲ 0.3.
    """
    distorted = np.asarray(distorted, dtype=np.float64)
    r_d = np.hypot(distorted[..., 0], distorted[..., 1])
    if k1 < 0 and np.any(r_d >= 2 / (3 * np.sqrt(-3 * k1))):
        raise ValueError(f"k1 = {k1}: radius {r_d.max():.3f} is beyond the turning point of the distortion")
    r = r_d.copy()
    for _ in range(iterations):
        r -= (r + k1 * r**3 - r_d) / (1 + 3 * k1 * r**2)
    scale = np.divide(r, r_d, out=np.ones_like(r), where=r_d > 0)
    return distorted * scale[..., None]


def warp_image(picture: np.ndarray, source: pycolmap.Camera, target: pycolmap.Camera, *, rows: int = 256) -> np.ndarray:
    """Resample ``picture``, taken with camera ``source``, as camera ``target`` (SIMPLE_RADIAL) sees it.

    For each output pixel: its normalised coordinates in ``target``, undistorted by
    :func:`undistort_radial`, projected with ``source`` (whatever its model, so the original's
    own distortion is removed in the same resampling), sampled bicubically; pixels whose ray
    falls outside ``picture`` are black. Pixel centres are at +0.5 (COLMAP convention). The
    output has ``target``'s size; ``rows`` output rows are mapped at a time (memory).
    """
    if target.model != pycolmap.CameraModelId.SIMPLE_RADIAL:
        raise ValueError(f"target camera must be SIMPLE_RADIAL, got {target.model}")
    if picture.shape[:2] != (source.height, source.width):
        size = f"{picture.shape[1]}×{picture.shape[0]}"
        raise ValueError(f"picture is {size}, its camera {source.width}×{source.height}")
    f, cx, cy, k1 = np.asarray(target.params, dtype=np.float64)
    output = np.zeros((target.height, target.width) + picture.shape[2:], dtype=picture.dtype)
    xs = (np.arange(target.width) + 0.5 - cx) / f
    for top in range(0, target.height, rows):
        ys = (np.arange(top, min(top + rows, target.height)) + 0.5 - cy) / f
        grid = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
        rays = np.hstack([undistort_radial(grid, k1), np.ones((len(grid), 1))])
        pixels = np.asarray(source.img_from_cam(rays), dtype=np.float64) - 0.5  # OpenCV: centres at integers
        maps = pixels.astype(np.float32).reshape(len(ys), target.width, 2)
        output[top : top + len(ys)] = cv2.remap(
            picture, maps[..., 0], maps[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        ).reshape(output[top : top + len(ys)].shape)
    return output


def mixed_warps(
    names: Sequence[str], seed: int, *, zoom: tuple[float, float] = MIXED_ZOOM, k1: tuple[float, float] = MIXED_K1
) -> dict[str, Warp]:
    """A :class:`Warp` for every image: zoom log-uniform in ``zoom``, k1 uniform in ``k1``.

    Drawn from ``numpy.random.default_rng(seed)`` in sorted-name order: the same seed and
    names give the same warps.
    """
    rng = np.random.default_rng(seed)
    warps = {}
    for name in sorted(names):
        factor = float(np.exp(rng.uniform(np.log(zoom[0]), np.log(zoom[1]))))
        warps[name] = Warp(zoom=factor, k1=float(rng.uniform(*k1)))
    return warps


def _draw_images(truth: pycolmap.Reconstruction, rng: np.random.Generator, count: tuple[int, int]) -> list[str]:
    """Names of ``count`` (inclusive range) posed images of ``truth`` drawn by ``rng``, sorted."""
    names = sorted(image.name for image in truth.images.values() if image.has_pose)
    chosen = rng.choice(names, size=min(len(names), int(rng.integers(count[0], count[1] + 1))), replace=False)
    return sorted(str(n) for n in chosen)


def far_warps(
    truth: pycolmap.Reconstruction,
    seed: int,
    *,
    count: tuple[int, int] = FAR_COUNT,
    focal: tuple[float, float] = FAR_FOCAL,
) -> dict[str, Warp]:
    """Warps making a few images of ``truth`` distant views: narrow central crops at full size.

    ``count`` (inclusive range) images are drawn from ``numpy.random.default_rng(seed)``; each
    gets a focal length log-uniform in ``focal`` times the default guess 1.2·max(w, h), that is
    a zoom of that focal over its own, and keeps its radial term (0 for a camera without one):
    its pixels are the original's, cropped about the centre and resampled, nothing else.
    """
    rng = np.random.default_rng(seed)
    warps = {}
    for name in _draw_images(truth, rng, count):
        camera = truth.find_image_with_name(name).camera
        target = float(np.exp(rng.uniform(np.log(focal[0]), np.log(focal[1])))) * 1.2 * max(camera.width, camera.height)
        warps[name] = Warp(zoom=target / camera.mean_focal_length(), k1=radial_term(camera))
    return warps


def distant_warps(
    truth: pycolmap.Reconstruction,
    seed: int,
    *,
    count: tuple[int, int] = DISTANT_COUNT,
    zoom: tuple[float, float] = DISTANT_ZOOM,
    k1: tuple[float, float] = DISTANT_K1,
    principal_offset: float = DISTANT_PRINCIPAL_OFFSET,
) -> dict[str, Warp]:
    """Warps making a few images of ``truth`` distant views of the middle of the scene, zoomed.

    Like the held-out courtyard's most zoomed photos: ``count`` (inclusive range) images drawn
    from ``numpy.random.default_rng(seed)``, each zoomed log-uniformly in ``zoom`` about its
    centre (a distant, nearly planar part of the scene fills it), with k1 uniform in ``k1`` on
    the zoomed focal, and a principal point off the centre as a real camera's, moved by the
    zoom: the original's where it has one off the centre (fountain-P11's calibrated cameras,
    15–17 px at 3072 px), else (a reference that holds it at the centre, as lund-door's) an
    offset uniform in ±``principal_offset``·width per axis. The other images stay.
    """
    rng = np.random.default_rng(seed)
    warps = {}
    for name in _draw_images(truth, rng, count):
        camera = truth.find_image_with_name(name).camera
        factor = float(np.exp(rng.uniform(np.log(zoom[0]), np.log(zoom[1]))))
        radial = float(rng.uniform(*k1))
        offset = rng.uniform(-principal_offset, principal_offset, size=2) * camera.width
        off_centre = max(
            abs(camera.principal_point_x - camera.width / 2), abs(camera.principal_point_y - camera.height / 2)
        )
        if off_centre >= 1.0:
            offset[:] = 0.0
        warps[name] = Warp(zoom=factor, k1=radial, principal_offset=(float(offset[0]), float(offset[1])))
    return warps


def radial_term(camera: pycolmap.Camera) -> float:
    """The first radial parameter of a SIMPLE_RADIAL or RADIAL camera, 0 for a model without one."""
    if camera.model in (pycolmap.CameraModelId.SIMPLE_RADIAL, pycolmap.CameraModelId.RADIAL):
        return float(camera.params[3])
    if camera.model in (pycolmap.CameraModelId.SIMPLE_PINHOLE, pycolmap.CameraModelId.PINHOLE):
        return 0.0
    raise ValueError(f"no radial term for camera model {camera.model}")


def warped_ground_truth(truth: pycolmap.Reconstruction, warps: Mapping[str, Warp]) -> pycolmap.Reconstruction:
    """Ground truth of the images of ``truth`` after the ``warps`` (see :func:`write_warped_images`).

    A new Reconstruction with ``truth``'s poses and one camera per image (camera and image ids
    from 1 in name order): :func:`warped_camera` for a warped image, a copy of its ``truth``
    camera for the others. It has no 3D points (their 2D observations no longer hold).
    """
    posed = {image.name: image for image in truth.images.values() if image.has_pose}
    missing = sorted(set(warps) - set(posed))
    if missing:
        raise ValueError(f"not in the ground truth (or without a pose): {missing}")
    result = pycolmap.Reconstruction()
    for index, name in enumerate(sorted(posed), start=1):
        image = posed[name]
        if name in warps:
            camera = warped_camera(image.camera, warps[name], camera_id=index)
        else:
            original = image.camera
            camera = pycolmap.Camera(
                camera_id=index,
                model=original.model,
                width=original.width,
                height=original.height,
                params=original.params,
            )
        result.add_camera_with_trivial_rig(camera)
        result.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=index, image_id=index), image.cam_from_world()
        )
    return result


def write_warped_images(
    source: Path, target: Path, truth: pycolmap.Reconstruction, warps: Mapping[str, Warp]
) -> pycolmap.Reconstruction:
    """Write the images of ``source`` to ``target``, those named in ``warps`` warped; their ground truth.

    Each warped image is :func:`warp_image` of the original from its ``truth`` camera to
    :func:`warped_camera`, written afresh (no EXIF; see :func:`write_cropped_images` for the
    files); the others are copied. ``source`` is not touched. Returns
    :func:`warped_ground_truth`.
    """
    result = warped_ground_truth(truth, warps)
    originals = {image.name: image.camera for image in truth.images.values()}

    def change(name: str) -> Callable[[np.ndarray], np.ndarray] | None:
        if name not in warps:
            return None
        camera = result.find_image_with_name(name).camera
        return lambda picture: warp_image(picture, originals[name], camera)

    _rewrite_images(source, target, change)
    return result


def prepare_warped(
    source: Path, reference: pycolmap.Reconstruction, warps: dict[str, Warp], work: Path
) -> pycolmap.Reconstruction:
    """Images of a mixed or far variant in ``work/images`` and its ground truth (also in ``work/ground_truth``).

    The images and the database ``work/database.db`` are kept from an earlier call with the
    same warps; when the warps differ both are made again (the database would hold the old
    images' features).
    """
    stamp = json.dumps({name: dataclasses.asdict(warp) for name, warp in sorted(warps.items())}, sort_keys=True)
    stamp_file = work / "warps.json"
    if stamp_file.is_file() and stamp_file.read_text() == stamp and (work / "images").is_dir():
        return warped_ground_truth(reference, warps)
    (work / "database.db").unlink(missing_ok=True)
    truth = write_warped_images(source, work / "images", reference, warps)
    with atomic_path(work / "ground_truth", directory=True) as tmp:
        truth.write_text(tmp)
    with atomic_path(stamp_file) as tmp:
        tmp.write_text(stamp)
    return truth


# --------------------------------------------------------------------------- databases


def build_database(
    image_dir: Path, database: Path, max_image_size: int, num_threads: int, *, use_exif_focal: bool = True
) -> dict[str, float]:
    """Features + exhaustive matching of a scene's images into ``database`` (steps done already are
    reused), as the benchmarks build it; seconds per step (``features_s``, ``matching_s``)."""
    features = FeaturesConfig(max_image_size=max_image_size, num_threads=num_threads, use_exif_focal=use_exif_focal)
    start = time.perf_counter()
    extract_features(image_dir, database, features)
    middle = time.perf_counter()
    match_features(database, MatchingConfig(method="exhaustive", num_threads=num_threads))
    return {"features_s": middle - start, "matching_s": time.perf_counter() - middle}
