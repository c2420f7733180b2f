"""Synthetic scenes: per-image focal lengths, consistent ground truth, database contents."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from p35p_sfm.synthetic import default_prior_focal, render_scene_images, synthesize_scene_database

pycolmap.logging.minloglevel = 2


def _reprojection_errors(rec: pycolmap.Reconstruction) -> np.ndarray:
    errors = []
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        for point2D in image.points2D:
            if point2D.has_point3D():
                xyz = rec.points3D[point2D.point3D_id].xyz
                projected = camera.img_from_cam(image.cam_from_world() * xyz)
                errors.append(np.linalg.norm(projected - point2D.xy))
    return np.array(errors)


def test_database_scene_has_per_image_focal_and_only_a_guess_in_the_database(tmp_path: Path) -> None:
    factors = [0.5, 0.8, 1.0, 1.5, 2.0, 3.0]
    truth = synthesize_scene_database(
        tmp_path / "scene.db", num_images=6, focal_factors=factors, noise_px=0.7, outlier_ratio=0.2, seed=3
    )
    prior = default_prior_focal(1024, 768)
    assert prior == pytest.approx(1228.8)
    focals = [truth.cameras[truth.images[i].camera_id].focal_length for i in sorted(truth.images)]
    np.testing.assert_allclose(focals, np.array(factors) * prior)
    assert len({image.camera_id for image in truth.images.values()}) == 6

    # The ground truth is exact; every observation lies inside its image.
    assert _reprojection_errors(truth).max() < 1e-6
    for image in truth.images.values():
        camera = truth.cameras[image.camera_id]
        xy = np.array([p.xy for p in image.points2D if p.has_point3D()])
        assert len(xy) > 100
        assert np.all((xy >= 0) & (xy < [camera.width, camera.height]))

    with pycolmap.Database.open(tmp_path / "scene.db") as database:
        for camera in database.read_all_cameras():
            assert camera.focal_length == pytest.approx(prior)
            assert not camera.has_prior_focal_length
        # Keypoints carry the noise, the ground truth does not.
        image_id = sorted(truth.images)[0]
        keypoints = database.read_keypoints(image_id)[:, :2]
        xy = np.array([p.xy for p in truth.images[image_id].points2D])
        assert np.std(keypoints - xy) == pytest.approx(0.7, rel=0.15)
        # A fifth of the verified matches are wrong.
        image1, image2 = sorted(truth.images)[:2]
        matches = database.read_two_view_geometry(image1, image2).inlier_matches
        points1, points2 = truth.images[image1].points2D, truth.images[image2].points2D
        correct = [
            points1[int(a)].has_point3D() and points1[int(a)].point3D_id == points2[int(b)].point3D_id
            for a, b in matches
        ]
        assert 1 - np.mean(correct) == pytest.approx(0.2, abs=0.02)


def test_groups_share_no_matches(tmp_path: Path) -> None:
    truth = synthesize_scene_database(tmp_path / "split.db", num_images=6, num_groups=2, seed=1)
    image_ids = sorted(truth.images)
    with pycolmap.Database.open(tmp_path / "split.db") as database:
        for i in image_ids[:3]:
            for j in image_ids[3:]:
                assert not database.exists_two_view_geometry(i, j)
        assert database.exists_two_view_geometry(image_ids[0], image_ids[1])
        assert database.exists_two_view_geometry(image_ids[3], image_ids[5])


def test_planar_scene_lies_exactly_on_a_plane_seen_from_one_side(tmp_path: Path) -> None:
    truth = synthesize_scene_database(tmp_path / "plane.db", num_images=5, planar=True, seed=2)
    xyz = np.array([p.xyz for p in truth.points3D.values()])
    assert np.abs(xyz[:, 2]).max() == 0.0
    assert np.ptp(xyz[:, 0]) > 1.0 and np.ptp(xyz[:, 1]) > 1.0
    assert _reprojection_errors(truth).max() < 1e-6
    for image in truth.images.values():
        assert image.projection_center()[2] > 0  # all above the plane
        assert image.num_points3D > 300


def test_rendered_images_match_the_ground_truth(tmp_path: Path) -> None:
    truth = render_scene_images(
        tmp_path / "images", num_images=3, width=320, height=240, focal_factors=[0.6, 1.0, 2.5], num_points3D=80
    )
    files = sorted(p.name for p in (tmp_path / "images").iterdir())
    assert files == sorted(image.name for image in truth.images.values())
    assert _reprojection_errors(truth).max() < 1e-6
    prior = default_prior_focal(320, 240)
    focals = sorted(camera.focal_length for camera in truth.cameras.values())
    np.testing.assert_allclose(focals, np.array([0.6, 1.0, 2.5]) * prior)


def test_bad_arguments_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="outlier_ratio"):
        synthesize_scene_database(tmp_path / "x.db", outlier_ratio=1.0)
    with pytest.raises(ValueError, match="focal_factors"):
        synthesize_scene_database(tmp_path / "x.db", num_images=3, focal_factors=[1.0, 2.0])
