"""A picture of an evaluation: camera centres from above, and focal errors per image.

Drawn with OpenCV, which needs no display and is already a dependency; encoded by
:func:`p35p_sfm.io.write_png`, which works whatever was imported first.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .errors import PipelineError
from .io import write_png

_WIDTH, _HEIGHT = 1600, 820
_MARGIN = 60
_TITLE_HEIGHT = 60
_FONT = cv2.FONT_HERSHEY_SIMPLEX
# Colours are BGR.
_WHITE = (255, 255, 255)
_BLACK = (30, 30, 30)
_GREY = (160, 160, 160)
_LIGHT = (225, 225, 225)
_TRUTH = (90, 60, 20)  # dark blue
_MODEL = (0, 140, 255)  # orange
_ERROR = (40, 40, 220)  # red
_BAR = (180, 120, 40)  # steel blue


def plot_evaluation(
    model: pycolmap.Reconstruction,
    ground_truth: pycolmap.Reconstruction,
    gt_from_model: pycolmap.Sim3d,
    path: Path,
) -> Path:
    """Draw ``model`` against ``ground_truth`` into a PNG at ``path`` and return it.

    Left: camera centres and viewing directions seen from above (projected on the
    plane of the two main axes of the ground-truth centres), the model's mapped
    into the ground-truth frame by ``gt_from_model``, a line from each true centre
    to its estimate. Right: the signed focal-length error of each image, in %.
    Images are matched by name; ground-truth images missing from the model are
    marked with a cross.
    """
    truth = {im.name: im for im in (ground_truth.images[i] for i in ground_truth.reg_image_ids())}
    if not truth:
        raise PipelineError("the ground truth has no images with a pose")
    estimated = {im.name: im for im in (model.images[i] for i in model.reg_image_ids())}
    names = sorted(truth)
    matched = [n for n in names if n in estimated]

    canvas = np.full((_HEIGHT, _WIDTH, 3), _WHITE, dtype=np.uint8)
    title = f"{len(matched)} of {len(names)} ground-truth images in the model"
    _text(canvas, title, (_MARGIN, 40), scale=0.9, thickness=2)
    half = _WIDTH // 2
    top_view = canvas[_TITLE_HEIGHT:, :half]
    _draw_top_view(top_view, truth, estimated, names, gt_from_model)
    focal = canvas[_TITLE_HEIGHT:, half:]
    errors = {n: 100.0 * (_focal(model, estimated[n]) / _focal(ground_truth, truth[n]) - 1.0) for n in matched}
    _draw_focal_errors(focal, names, errors)

    return write_png(Path(path), canvas[:, :, ::-1])  # not cv2.imencode: see write_png


def _draw_top_view(
    panel: np.ndarray,
    truth: dict[str, pycolmap.Image],
    estimated: dict[str, pycolmap.Image],
    names: list[str],
    gt_from_model: pycolmap.Sim3d,
) -> None:
    centers = np.array([truth[n].projection_center() for n in names])
    directions = np.array([truth[n].viewing_direction() for n in names])
    matched = np.array([n in estimated for n in names])
    found = [estimated[n] for n in names if n in estimated]
    aligned = np.array([gt_from_model * im.projection_center() for im in found]).reshape(-1, 3)
    aligned_directions = np.array([gt_from_model.rotation.matrix() @ im.viewing_direction() for im in found]).reshape(
        -1, 3
    )
    center_errors = np.linalg.norm(aligned - centers[matched], axis=1)

    mean = centers.mean(axis=0)
    # The two main axes of the true centres span the plane seen from above.
    plane = np.linalg.svd(centers - mean)[2][:2].T
    truth_2d = (centers - mean) @ plane
    model_2d = (aligned - mean) @ plane

    height, width = panel.shape[:2]
    box = (_MARGIN, 20, width - _MARGIN, height - 110)  # x0, y0, x1, y1
    cv2.rectangle(panel, box[:2], box[2:], _LIGHT, 1)
    points = np.vstack([truth_2d, model_2d])
    low, high = points.min(axis=0), points.max(axis=0)
    extent = float((high - low).max())
    if extent < 1e-9:  # a single camera: any scale will do
        extent = 1.0
    pixels_per_unit = 0.85 * min(box[2] - box[0], box[3] - box[1]) / extent
    middle = (low + high) / 2
    box_middle = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
    # Image rows grow downwards: flip the second axis.
    flip = np.array([pixels_per_unit, -pixels_per_unit])

    def to_pixel(xy: np.ndarray) -> tuple[int, int]:
        u, v = np.round(box_middle + (xy - middle) * flip).astype(int)
        return int(u), int(v)

    tick = 0.06 * extent  # length of the viewing-direction ticks, in scene units
    for xy in truth_2d[~matched]:
        _cross(panel, to_pixel(xy), _GREY)
    for xy, model_xy in zip(truth_2d[matched], model_2d):
        cv2.line(panel, to_pixel(xy), to_pixel(model_xy), _ERROR, 1, cv2.LINE_AA)
    for xy, direction in zip(truth_2d[matched], directions[matched] @ plane):
        cv2.line(panel, to_pixel(xy), to_pixel(xy + tick * _unit(direction)), _TRUTH, 1, cv2.LINE_AA)
        cv2.circle(panel, to_pixel(xy), 6, _TRUTH, 2, cv2.LINE_AA)
    for xy, direction in zip(model_2d, aligned_directions @ plane):
        cv2.line(panel, to_pixel(xy), to_pixel(xy + tick * _unit(direction)), _MODEL, 2, cv2.LINE_AA)
        cv2.circle(panel, to_pixel(xy), 4, _MODEL, -1, cv2.LINE_AA)

    _scale_bar(panel, (box[0] + 10, box[3] - 15), pixels_per_unit, extent)
    y = height - 80
    _text(panel, "camera centres from above", (box[0], y), scale=0.7, thickness=2)
    cv2.circle(panel, (box[0] + 8, y + 27), 6, _TRUTH, 2, cv2.LINE_AA)
    _text(panel, "ground truth", (box[0] + 22, y + 33))
    cv2.circle(panel, (box[0] + 168, y + 27), 4, _MODEL, -1, cv2.LINE_AA)
    _text(panel, "reconstruction (aligned)", (box[0] + 180, y + 33))
    _cross(panel, (box[0] + 418, y + 27), _GREY)
    _text(panel, "not registered", (box[0] + 430, y + 33))
    if len(center_errors):
        summary = (
            f"centre error: median {np.median(center_errors):.3g}, max {center_errors.max():.3g} (ground-truth units)"
        )
        _text(panel, summary, (box[0], y + 60))


def _draw_focal_errors(panel: np.ndarray, names: list[str], errors: dict[str, float]) -> None:
    height, width = panel.shape[:2]
    label_height = 120
    box = (_MARGIN + 30, 20, width - _MARGIN, height - 80 - label_height)
    limit = max([abs(e) for e in errors.values()] + [1.0])
    step = _nice_step(2 * limit)
    limit = step * math.ceil(limit / step)

    def to_row(value: float) -> int:
        return round(box[1] + (limit - value) / (2 * limit) * (box[3] - box[1]))

    for k in range(-round(limit / step), round(limit / step) + 1):
        value = k * step
        row = to_row(value)
        cv2.line(panel, (box[0], row), (box[2], row), _BLACK if k == 0 else _LIGHT, 1)
        label = f"{value:+.3g}%" if k else "0%"
        _text(panel, label, (box[0] - 8 - _text_width(label), row + 5))
    slot = (box[2] - box[0]) / len(names)
    bar_width = max(1, min(60, round(0.7 * slot)))
    label_every = math.ceil(len(names) / max(1, (box[2] - box[0]) // 16))
    zero = to_row(0.0)
    for i, n in enumerate(names):
        middle = round(box[0] + (i + 0.5) * slot)
        if n in errors:
            row = to_row(errors[n])
            cv2.rectangle(
                panel,
                (middle - bar_width // 2, min(row, zero)),
                (middle - bar_width // 2 + bar_width - 1, max(row, zero)),
                _BAR,
                -1,
            )
        else:
            _cross(panel, (middle, zero), _GREY)
        if i % label_every == 0:
            _vertical_text(panel, _short(n), (middle, box[3] + 8), label_height)
    y = height - 50
    _text(panel, "focal length error per image (estimate / truth - 1)", (box[0], y), scale=0.7, thickness=2)
    if errors:
        values = np.abs(list(errors.values()))
        _text(panel, f"|error|: median {np.median(values):.3g}%, max {values.max():.3g}%", (box[0], y + 30))


def _focal(rec: pycolmap.Reconstruction, image: pycolmap.Image) -> float:
    return rec.cameras[image.camera_id].mean_focal_length()


def _unit(v: np.ndarray) -> np.ndarray:
    norm = float(np.linalg.norm(v))
    return v / norm if norm > 1e-12 else np.zeros_like(v)


def _nice_step(span: float, ticks: int = 6) -> float:
    """A round tick spacing (1, 2 or 5 times a power of ten) giving about ``ticks`` ticks."""
    raw = span / ticks
    power = 10.0 ** math.floor(math.log10(raw))
    return next(m * power for m in (1, 2, 5, 10) if m * power >= raw)


def _scale_bar(panel: np.ndarray, origin: tuple[int, int], pixels_per_unit: float, extent: float) -> None:
    length = _nice_step(extent, ticks=5)
    x, y = origin
    end = x + round(length * pixels_per_unit)
    cv2.line(panel, (x, y), (end, y), _BLACK, 2)
    for tip in (x, end):
        cv2.line(panel, (tip, y - 4), (tip, y + 4), _BLACK, 2)
    _text(panel, f"{length:g}", (end + 6, y + 5))


def _cross(panel: np.ndarray, center: tuple[int, int], color: tuple[int, int, int]) -> None:
    cv2.drawMarker(panel, center, color, cv2.MARKER_TILTED_CROSS, 12, 2)


def _text(panel: np.ndarray, text: str, origin: tuple[int, int], *, scale: float = 0.5, thickness: int = 1) -> None:
    cv2.putText(panel, text, origin, _FONT, scale, _BLACK, thickness, cv2.LINE_AA)


def _text_width(text: str, scale: float = 0.5) -> int:
    return cv2.getTextSize(text, _FONT, scale, 1)[0][0]


def _short(name: str, length: int = 16) -> str:
    """The end of the file stem: the part that tells images of one camera apart."""
    stem = Path(name).stem
    return stem if len(stem) <= length else ".." + stem[-(length - 2) :]


def _vertical_text(panel: np.ndarray, text: str, top_center: tuple[int, int], length: int) -> None:
    """Write ``text`` reading upwards, its end just below ``top_center``."""
    (w, h), base = cv2.getTextSize(text, _FONT, 0.4, 1)
    strip = np.full((h + base + 2, length, 3), _WHITE, dtype=np.uint8)
    cv2.putText(strip, text, (length - w, h), _FONT, 0.4, _BLACK, 1, cv2.LINE_AA)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    x0 = top_center[0] - strip.shape[1] // 2
    y0 = top_center[1]
    x1, y1 = min(x0 + strip.shape[1], panel.shape[1]), min(y0 + strip.shape[0], panel.shape[0])
    if x0 >= 0:
        # Darkest wins, so neighbouring labels do not erase each other.
        np.minimum(panel[y0:y1, x0:x1], strip[: y1 - y0, : x1 - x0], out=panel[y0:y1, x0:x1])
