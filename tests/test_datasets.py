"""The cropped, mixed, far and distant variants' image writers (no dataset needed: made-up pictures)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from p35p_sfm.testing.datasets import (
    DISTANT_K1,
    DISTANT_ZOOM,
    FAR_COUNT,
    FAR_FOCAL,
    MIXED_K1,
    MIXED_ZOOM,
    Warp,
    crop_ground_truth,
    crop_window,
    distant_warps,
    far_warps,
    mixed_warps,
    undistort_radial,
    warped_camera,
    write_cropped_images,
    write_warped_images,
)


def test_crops_selected_images_of_any_suffix_case_and_copies_the_rest(tmp_path: Path) -> None:
    source, target = tmp_path / "source", tmp_path / "target"
    source.mkdir()
    rng = np.random.default_rng(0)
    picture = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    for name in ("0000.JPG", "0001.jpeg", "0002.png", "0003.PNG"):
        assert cv2.imwrite(str(source / name), picture)
    (source / "notes.txt").write_text("not an image")

    cropped = write_cropped_images(source, target, crop=lambda name: int(Path(name).stem) % 2 == 1)

    assert cropped == ["0001.jpeg", "0003.PNG"]
    assert sorted(p.name for p in target.iterdir()) == ["0000.JPG", "0001.jpeg", "0002.png", "0003.PNG"]
    for name in ("0000.JPG", "0002.png"):
        assert (target / name).read_bytes() == (source / name).read_bytes()
    x0, y0, w, h = crop_window(96, 64)
    for name in cropped:
        crop = cv2.imread(str(target / name))
        assert crop.shape == (h, w, 3)
    # The PNG crop is lossless: exactly the window of the source.
    assert np.array_equal(cv2.imread(str(target / "0003.PNG")), picture[y0 : y0 + h, x0 : x0 + w])


def test_zoomed_crop_maps_pixels_as_its_ground_truth_says(tmp_path: Path) -> None:
    """A digital zoom: a blob at (u, v) lands where the zoomed camera's principal point and focal put it."""
    width, height, fraction = 300, 200, 0.3
    u, v = 160.3, 95.7  # pixel coordinates, (0, 0) at the top-left corner as in COLMAP
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    blob = np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * 2.0**2))
    source, target = tmp_path / "source", tmp_path / "target"
    source.mkdir()
    assert cv2.imwrite(str(source / "a.png"), np.round(255 * blob).astype(np.uint8))

    assert write_cropped_images(source, target, crop=lambda _: True, fraction=fraction, zoom=True) == ["a.png"]

    zoomed = cv2.imread(str(target / "a.png"), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    assert zoomed.shape == (height, width)
    weights = np.clip(zoomed - 20, 0, None)
    centroid = (np.sum(weights * xs) / weights.sum(), np.sum(weights * ys) / weights.sum())
    x0, y0, w, h = crop_window(width, height, fraction)
    expected = ((u - x0) * width / w, (v - y0) * height / h)
    assert np.allclose(centroid, expected, atol=0.3)

    truth = pycolmap.Reconstruction()
    # Principal point on the blob: it must stay on it.
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=width, height=height, params=[500.0, 510.0, u, v])
    truth.add_camera_with_trivial_rig(camera)
    truth.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1), pycolmap.Rigid3d())
    zoomed_camera = crop_ground_truth(truth, ["a.png"], fraction=fraction, zoom=True).cameras[1]
    assert (zoomed_camera.width, zoomed_camera.height) == (width, height)
    assert np.allclose(zoomed_camera.params, [500 * width / w, 510 * height / h, *expected])


# --------------------------------------------------------------------------- mixed and far variants


def _blob_picture(width: int, height: int, centres: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """Grey picture with a Gaussian dot (peak 250) at each pixel position (COLMAP convention)."""
    xs, ys = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    picture = np.zeros((height, width))
    for u, v in centres:
        picture = np.maximum(picture, np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / (2 * sigma**2)))
    return np.round(250 * picture).astype(np.uint8)


def _centroid(picture: np.ndarray, near: np.ndarray, radius: int = 7) -> np.ndarray:
    """Intensity centroid (COLMAP pixel convention) of the dot in the window around ``near``."""
    u0, v0 = int(near[0]), int(near[1])
    window = picture[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1].astype(np.float64)
    xs, ys = np.meshgrid(np.arange(u0 - radius, u0 + radius + 1) + 0.5, np.arange(v0 - radius, v0 + radius + 1) + 0.5)
    weights = np.clip(window - 10, 0, None)
    return np.array([np.sum(weights * xs), np.sum(weights * ys)]) / weights.sum()


def test_undistort_radial_inverts_simple_radial_as_colmap_does() -> None:
    rng = np.random.default_rng(1)
    undistorted = rng.uniform(-0.6, 0.6, (500, 2))
    for k1 in (-0.1, -0.03, 0.0, 0.05):
        distorted = undistorted * (1 + k1 * np.sum(undistorted**2, axis=1, keepdims=True))
        assert np.allclose(undistort_radial(distorted, k1), undistorted, atol=1e-12)
        camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=100, height=100, params=[1.0, 0.0, 0.0, k1])
        assert np.allclose(camera.cam_from_img(distorted), undistorted, atol=1e-9)
    with pytest.raises(ValueError, match="turning point"):
        undistort_radial(np.array([[1.3, 0.0]]), -0.1)


@pytest.mark.parametrize(
    ("model", "params", "warp"),
    [
        # fountain-like: PINHOLE with fx ≠ fy and the principal point off the centre
        ("PINHOLE", [300.0, 304.0, 152.0, 113.0], Warp(zoom=1.6, k1=-0.1)),
        ("PINHOLE", [300.0, 304.0, 152.0, 113.0], Warp(zoom=1.0, k1=0.05)),
        # lund-door-like: a distorted original, its own k replaced by the drawn one
        ("SIMPLE_RADIAL", [260.0, 160.0, 120.0, -0.034], Warp(zoom=1.3, k1=-0.06)),
        # a far crop: the original's k kept, a narrow view
        ("SIMPLE_RADIAL", [260.0, 160.0, 120.0, -0.034], Warp(zoom=4.0, k1=-0.034)),
    ],
)
def test_warped_image_shows_a_point_where_its_ground_truth_projects_it(
    tmp_path: Path, model: str, params: list[float], warp: Warp
) -> None:
    """Dots drawn where the original camera sees 3D points land where the warped ground truth projects them."""
    width, height = 320, 240
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.1, -0.2, 0.05])), np.array([0.3, -0.1, 2.0]))
    original = pycolmap.Camera(camera_id=1, model=model, width=width, height=height, params=params)
    truth = pycolmap.Reconstruction()
    truth.add_camera_with_trivial_rig(original)
    truth.add_image_with_trivial_frame(pycolmap.Image(name="a.png", camera_id=1, image_id=1), pose)
    truth.add_image_with_trivial_frame(pycolmap.Image(name="b.png", camera_id=1, image_id=2), pose)

    # 3D points whose warped images fall on a grid reaching near the corners of the output.
    target = warped_camera(original, warp)
    grid = np.array([(u, v) for u in (20.0, 95.3, 160.0, 231.7, 300.0) for v in (18.0, 77.4, 120.0, 170.2, 222.0)])
    rays = np.hstack([target.cam_from_img(grid), np.ones((len(grid), 1))])
    world = (rays * 3.0 - pose.translation) @ pose.rotation.matrix()  # 3 units in front of the camera
    cam = world @ pose.rotation.matrix().T + pose.translation
    source_dots = original.img_from_cam(cam)
    inside = np.all((source_dots > 8) & (source_dots < [width - 8, height - 8]), axis=1)
    assert inside.sum() >= 9  # the far crop sees only the middle of the original

    source, out = tmp_path / "source", tmp_path / "out"
    source.mkdir()
    picture = _blob_picture(width, height, source_dots[inside], sigma=1.5 if warp.zoom < 2 else 0.8)
    assert cv2.imwrite(str(source / "a.png"), picture) and cv2.imwrite(str(source / "b.png"), picture)
    before = {p.name: p.read_bytes() for p in source.iterdir()}

    gt = write_warped_images(source, out, truth, {"a.png": warp})

    assert {p.name: p.read_bytes() for p in source.iterdir()} == before  # input untouched
    assert (out / "b.png").read_bytes() == before["b.png"]  # not warped: copied
    assert sorted(i.name for i in gt.images.values()) == ["a.png", "b.png"]
    assert len(gt.cameras) == 2 and gt.num_points3D() == 0  # one camera per image
    image = gt.find_image_with_name("a.png")
    camera = image.camera
    assert camera.model == pycolmap.CameraModelId.SIMPLE_RADIAL
    assert camera.params[0] == pytest.approx(warp.zoom * original.mean_focal_length())
    assert camera.params[3] == warp.k1
    assert np.allclose(image.cam_from_world().matrix(), pose.matrix())
    assert gt.find_image_with_name("b.png").camera.params.tolist() == params

    warped = cv2.imread(str(out / "a.png"), cv2.IMREAD_GRAYSCALE)
    assert warped.shape == (height, width)
    expected = camera.img_from_cam(world[inside] @ pose.rotation.matrix().T + pose.translation)
    assert np.allclose(expected, grid[inside], atol=1e-6)
    found = np.array([_centroid(warped, e) for e in expected])
    assert np.max(np.linalg.norm(found - expected, axis=1)) < 0.15


def test_warped_jpeg_has_no_exif_and_originals_are_never_overwritten(tmp_path: Path) -> None:
    source, out = tmp_path / "source", tmp_path / "out"
    source.mkdir()
    jpeg = cv2.imencode(".jpg", np.full((60, 80, 3), 128, np.uint8))[1].tobytes()
    tiff = b"MM\x00*\x00\x00\x00\x08\x00\x00\x00\x00\x00\x00"  # empty IFD
    app1 = b"Exif\x00\x00" + tiff
    (source / "a.JPG").write_bytes(jpeg[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + jpeg[2:])
    truth = pycolmap.Reconstruction()
    camera = pycolmap.Camera(camera_id=1, model="SIMPLE_PINHOLE", width=80, height=60, params=[90, 40, 30])
    truth.add_camera_with_trivial_rig(camera)
    truth.add_image_with_trivial_frame(pycolmap.Image(name="a.JPG", camera_id=1, image_id=1), pycolmap.Rigid3d())
    assert b"Exif" in (source / "a.JPG").read_bytes()

    with pytest.raises(ValueError, match="never over them"):
        write_warped_images(source, source, truth, {"a.JPG": Warp(zoom=1.5, k1=0.02)})
    write_warped_images(source, out, truth, {"a.JPG": Warp(zoom=1.5, k1=0.02)})

    assert b"Exif" not in (out / "a.JPG").read_bytes()
    assert cv2.imread(str(out / "a.JPG")).shape == (60, 80, 3)


def test_mixed_warps_are_seeded_and_drawn_from_their_ranges() -> None:
    names = [f"{i:04d}.jpg" for i in range(200)]
    warps = mixed_warps(names, seed=3)
    assert warps == mixed_warps(list(reversed(names)), seed=3)
    assert warps != mixed_warps(names, seed=4)
    zooms = np.array([w.zoom for w in warps.values()])
    k1s = np.array([w.k1 for w in warps.values()])
    assert np.all((zooms >= MIXED_ZOOM[0]) & (zooms <= MIXED_ZOOM[1]))
    assert np.all((k1s >= MIXED_K1[0]) & (k1s <= MIXED_K1[1]))
    # log-uniform: about as many zooms below √3 as above
    assert 70 < np.sum(zooms < np.sqrt(3)) < 130


def test_far_warps_make_a_few_images_distant_views_and_keep_their_radial_term() -> None:
    truth = pycolmap.Reconstruction()
    truth.add_camera_with_trivial_rig(
        pycolmap.Camera(camera_id=1, model="SIMPLE_RADIAL", width=1296, height=1936, params=[2435.0, 648, 968, -0.03])
    )
    for image_id in range(1, 13):
        truth.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{image_id:02d}.jpg", camera_id=1, image_id=image_id), pycolmap.Rigid3d()
        )
    chosen = set()
    for seed in range(8):
        warps = far_warps(truth, seed)
        assert warps == far_warps(truth, seed)
        assert FAR_COUNT[0] <= len(warps) <= FAR_COUNT[1]
        for warp in warps.values():
            focal = warp.zoom * 2435.0 / (1.2 * 1936)
            assert FAR_FOCAL[0] <= focal <= FAR_FOCAL[1]
            assert warp.k1 == -0.03
        chosen |= set(warps)
    assert len(chosen) > 6  # the seed picks the images


def test_distant_warps_zoom_a_few_images_with_their_own_k1_and_an_off_centre_principal_point() -> None:
    truth = pycolmap.Reconstruction()
    cameras = {1: [2435.0, 648, 968, -0.03], 2: [2435.0, 630, 980, -0.03]}  # at the centre / off it
    for camera_id, params in cameras.items():
        truth.add_camera_with_trivial_rig(
            pycolmap.Camera(camera_id=camera_id, model="SIMPLE_RADIAL", width=1296, height=1936, params=params)
        )
    for image_id in range(1, 13):
        image = pycolmap.Image(name=f"{image_id:02d}.jpg", camera_id=1 + image_id % 2, image_id=image_id)
        truth.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    offsets = []
    for seed in range(8):
        warps = distant_warps(truth, seed)
        assert warps == distant_warps(truth, seed)
        assert FAR_COUNT[0] <= len(warps) <= FAR_COUNT[1]
        for name, warp in warps.items():
            assert DISTANT_ZOOM[0] <= warp.zoom <= DISTANT_ZOOM[1]
            assert DISTANT_K1[0] <= warp.k1 <= DISTANT_K1[1]
            original = truth.find_image_with_name(name).camera
            camera = warped_camera(original, warp)
            if original.camera_id == 2:  # a real camera's offset is kept (and moved by the zoom)
                assert warp.principal_offset == (0.0, 0.0)
            else:
                offsets.append(warp.principal_offset)
            assert camera.principal_point_x - 648 == pytest.approx(
                warp.zoom * (original.principal_point_x + warp.principal_offset[0] - 648)
            )
            assert camera.params[3] == warp.k1
    offsets = np.abs(np.array(offsets))
    assert offsets.max() <= 0.01 * 1296 and offsets.max() > 3  # tens of pixels at 3000 px
