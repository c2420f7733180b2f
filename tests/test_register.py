"""``register``: new images of unknown focal length into an existing model.

Leave-one-out on fountain-P11 (reduced size) and on a rendered synthetic scene, a centre crop,
an exactly planar scene (stock pycolmap's P4Pf measured beside ours), an image of another
scene, retrieval of candidates, and the input model left byte-identical.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pycolmap
import pytest

from p35p_sfm.errors import PipelineError
from p35p_sfm.evaluate import evaluate_model, load_ground_truth, pose_errors
from p35p_sfm.events import BundleAdjusted, ImageRegistered, ModelFinished
from p35p_sfm.features import FeaturesConfig, extract_features
from p35p_sfm.io import load_model
from p35p_sfm.mapper import MapperConfig, run_mapper
from p35p_sfm.matching import MatchingConfig, match_features
from p35p_sfm.register import RegisterConfig, register_images, write_outputs
from p35p_sfm.synthetic import DEMO_FOCAL_FACTORS, render_planar_lattice_images, render_scene_images
from p35p_sfm.testing.registration import measure_registration, model_without

pycolmap.logging.minloglevel = 2

LEFT_OUT = "0005.jpg"

FEATURES = FeaturesConfig(max_image_size=400, num_threads=2)
MATCHING = MatchingConfig(num_threads=2)
MAPPER = MapperConfig(num_threads=2)


def _reconstruct(
    image_dir: Path, names: list[str], work: Path, features: FeaturesConfig
) -> tuple[pycolmap.Reconstruction, Path]:
    database = work / "database.db"
    extract_features(image_dir, database, features, names)
    match_features(database, MATCHING)
    models = run_mapper(database, None, MAPPER)
    assert models, f"no model from {image_dir}"
    return models[0], database


def _hashes(*paths: Path) -> dict[str, str]:
    """SHA-256 of every file under (or at) ``paths``."""
    files = [f for p in paths for f in ([p] if p.is_file() else sorted(p.rglob("*"))) if f.is_file()]
    return {str(f): hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


def _errors(model: pycolmap.Reconstruction, result, truth: pycolmap.Reconstruction, name: str):
    """Rotation (°), centre and focal error of image ``name`` of ``result``, in the frame of ``model``."""
    row = next(r for r in result.images if r.name == name)
    assert row.registered, row.reason
    sim3 = evaluate_model(model, truth).sim3
    image = result.reconstruction.images[row.image_id]
    truth_image = truth.find_image_with_name(name)
    rotation, centre = pose_errors(image.cam_from_world(), truth_image, sim3)
    truth_focal = truth.cameras[truth_image.camera_id].mean_focal_length()
    return rotation, centre, abs(row.focal.focal_length - truth_focal) / truth_focal


# --------------------------------------------------------------------------- fountain-P11


@pytest.fixture(scope="module")
def fountain(fountain_dir: Path, lund_door_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """Model of fountain-P11 without 0005 (400 px); 0005, its centre crop and a lund-door image registered."""
    work = tmp_path_factory.mktemp("fountain")
    names = sorted(p.name for p in (fountain_dir / "images").glob("*.jpg") if p.name != LEFT_OUT)
    model, database = _reconstruct(fountain_dir / "images", names, work, FEATURES)
    model_dir = work / "model"
    model_dir.mkdir()
    model.write(model_dir)

    # Centre crop at half size: same focal in pixels, principal point still near the centre.
    picture = cv2.imread(str(fountain_dir / "images" / LEFT_OUT))
    height, width = picture.shape[:2]
    crop = work / "new" / "0005_crop.jpg"
    crop.parent.mkdir()
    cv2.imwrite(
        str(crop),
        picture[height // 4 : height // 4 + height // 2, width // 4 : width // 4 + width // 2],
        [cv2.IMWRITE_JPEG_QUALITY, 95],
    )

    before = _hashes(model_dir, database)
    loaded = load_model(model_dir)
    events: list = []
    out = work / "out"
    result = register_images(
        loaded,
        database,
        [fountain_dir / "images" / LEFT_OUT, crop, lund_door_dir / "images" / "DSC_0001.JPG"],
        features=FEATURES,
        matching=MATCHING,
        mapper=MAPPER,
        database_out=out / "database.db",
        observers=[events.append],
    )
    write_outputs(result, out)
    print(result.format_table())
    return SimpleNamespace(
        model=model,
        model_dir=model_dir,
        database=database,
        loaded=loaded,
        truth=load_ground_truth(fountain_dir),
        result=result,
        events=events,
        out=out,
        before=before,
        after=_hashes(model_dir, database),
        crop=crop,
    )


def test_fountain_leave_one_out_recovers_pose_and_focal(fountain) -> None:
    own = evaluate_model(fountain.model, fountain.truth).summary()
    rotation, centre, focal = _errors(fountain.model, fountain.result, fountain.truth, LEFT_OUT)
    print(
        f"\n{LEFT_OUT}: rotation {rotation:.3f}°, centre {1000 * centre:.1f} mm "
        f"(model's own median {1000 * own['center_error_median']:.1f} mm), focal {100 * focal:.2f} %"
    )
    row = fountain.result.images[0]
    assert row.estimator == "p35p"
    assert row.num_inliers >= 0.8 * row.num_correspondences
    assert rotation < 0.5
    assert centre < 2 * own["center_error_median"]
    assert focal < 0.01
    assert row.mean_reprojection_error < 2.0
    camera = fountain.result.reconstruction.cameras[fountain.result.reconstruction.images[row.image_id].camera_id]
    assert camera.model == pycolmap.CameraModelId.SIMPLE_RADIAL
    assert (camera.principal_point_x, camera.principal_point_y) == (camera.width / 2, camera.height / 2)


def test_a_centre_crop_registers_with_the_same_focal_in_pixels(fountain) -> None:
    row = fountain.result.images[1]
    assert row.registered, row.reason
    image = fountain.result.reconstruction.images[row.image_id]
    camera = fountain.result.reconstruction.cameras[image.camera_id]
    assert (camera.width, camera.height) == (1536, 1024)
    truth_focal = fountain.truth.find_image_with_name(LEFT_OUT).camera.mean_focal_length()
    print(f"\ncrop: focal {row.focal.focal_length:.1f} px, ground truth {truth_focal:.1f} px")
    assert abs(row.focal.focal_length - truth_focal) / truth_focal < 0.01
    # The crop sees what the full image sees, from the same place.
    full = fountain.result.reconstruction.images[fountain.result.images[0].image_id]
    angle = np.degrees((image.cam_from_world().rotation * full.cam_from_world().rotation.inverse()).angle())
    assert angle < 0.5


def test_an_image_of_another_scene_is_rejected(fountain) -> None:
    row = fountain.result.images[2]
    assert row.name == "DSC_0001.JPG"
    assert not row.registered and row.reason
    assert fountain.result.reconstruction.find_image_with_name(row.name) is None


def test_the_input_model_and_database_are_untouched(fountain) -> None:
    assert fountain.before == fountain.after
    assert fountain.loaded.num_reg_images() == 10
    assert fountain.loaded.find_image_with_name(LEFT_OUT) is None
    assert fountain.result.reconstruction.num_reg_images() == 12


def test_the_model_cameras_and_poses_are_held(fountain) -> None:
    """``refine_model_cameras`` and ``refine_model_poses`` are off by default: the adjustments
    move the new images and points but leave every model image's camera and pose as it was.

    Poses to 1e-12, not to the bit: pycolmap's adjuster re-normalizes the rotation of every frame
    in its problem, held ones too (a change of ~1e-15 when a model image joins a local bundle; a
    refined pose moves by orders of magnitude more)."""
    assert not RegisterConfig().refine_model_cameras and not RegisterConfig().refine_model_poses
    out = fountain.result.reconstruction
    for image in fountain.loaded.images.values():
        if image.has_pose:
            after = out.images[image.image_id]
            assert np.array_equal(after.camera.params, image.camera.params)
            assert np.allclose(after.cam_from_world().matrix(), image.cam_from_world().matrix(), rtol=0, atol=1e-12)


def test_outputs_and_events(fountain) -> None:
    written = load_model(fountain.out / "sparse" / "0")
    assert written.num_reg_images() == 12
    assert written.num_points3D() > fountain.model.num_points3D()
    assert (fountain.out / "sparse" / "0" / "points.ply").stat().st_size > 1000
    report = json.loads((fountain.out / "register.json").read_text())
    assert [image["registered"] for image in report["images"]] == [True, True, False]
    assert report["model"]["num_images_before"] == 10 and report["model"]["num_images_after"] == 12
    assert report["images"][2]["reason"]
    # The kept working database pairs with the output model: same ids, same 2D points.
    with pycolmap.Database.open(fountain.out / "database.db") as db:
        for image in written.images.values():
            assert db.read_image(image.image_id).name == image.name
            assert db.num_keypoints_for_image(image.image_id) == image.num_points2D()
    registered = [e for e in fountain.events if isinstance(e, ImageRegistered)]
    assert [e.image_id for e in registered] == [r.image_id for r in fountain.result.images[:2]]
    assert all(e.estimator == "p35p" for e in registered)
    # One local adjustment per registered image, then the joint one of both.
    assert sum(isinstance(e, BundleAdjusted) for e in fountain.events) == 3
    assert isinstance(fountain.events[-1], ModelFinished)


def _register_left_out(fountain, fountain_dir: Path, config: RegisterConfig, events: list | None = None):
    """The fixture's left-out image registered again into its model with ``config``."""
    return register_images(
        fountain.loaded,
        fountain.database,
        [fountain_dir / "images" / LEFT_OUT],
        config=config,
        features=FEATURES,
        matching=MATCHING,
        mapper=MAPPER,
        observers=[] if events is None else [events.append],
    )


def test_the_final_adjustment_holds_the_model(fountain, fountain_dir: Path) -> None:
    """The joint adjustment alone (no local ones) moves the new image and its points only: the
    model's images keep their poses and cameras to the bit, and the new focal stays right."""
    events: list = []
    result = _register_left_out(
        fountain, fountain_dir, RegisterConfig(local_bundle_adjustment=False, final_adjustment=True), events
    )
    assert sum(isinstance(e, BundleAdjusted) for e in events) == 1
    out = result.reconstruction
    for image in fountain.loaded.images.values():
        if image.has_pose:
            kept = out.images[image.image_id]
            assert np.array_equal(kept.cam_from_world().matrix(), image.cam_from_world().matrix())
            assert np.array_equal(kept.camera.params, image.camera.params)
    rotation, _, focal = _errors(fountain.model, result, fountain.truth, LEFT_OUT)
    print(f"\n{LEFT_OUT}, joint adjustment only: rotation {rotation:.3f}°, focal {100 * focal:.2f} %")
    assert rotation < 0.5
    assert focal < 0.01


def test_model_poses_refined_when_asked(fountain, fountain_dir: Path) -> None:
    """With ``refine_model_poses`` the local adjustment moves the model's images near the new one
    (gauge by three points, as in mapping); the cameras stay held and the new focal right."""
    result = _register_left_out(fountain, fountain_dir, RegisterConfig(refine_model_poses=True, final_adjustment=False))
    out = result.reconstruction
    model_images = [image for image in fountain.loaded.images.values() if image.has_pose]
    moved = [
        image.name
        for image in model_images
        # moved by far more than the re-normalization of a held rotation (~1e-15)
        if np.abs(out.images[image.image_id].cam_from_world().matrix() - image.cam_from_world().matrix()).max() > 1e-9
    ]
    assert moved
    assert all(np.array_equal(out.images[i.image_id].camera.params, i.camera.params) for i in model_images)
    rotation, _, focal = _errors(fountain.model, result, fountain.truth, LEFT_OUT)
    print(f"\n{LEFT_OUT}, model poses refined: {len(moved)} moved, rotation {rotation:.3f}°, focal {100 * focal:.2f} %")
    assert rotation < 0.5
    assert focal < 0.01


def test_retrieval_picks_the_candidates_of_a_large_model(fountain, fountain_dir: Path, tmp_path: Path) -> None:
    # Lowering the threshold makes the 10-image model "large".
    config = RegisterConfig(retrieval_min_images=5, retrieval_num_images=4)
    result = register_images(
        fountain.loaded,
        fountain.database,
        [fountain_dir / "images" / LEFT_OUT],
        config=config,
        features=FEATURES,
        matching=MATCHING,
        mapper=MAPPER,
    )
    row = result.images[0]
    assert row.registered, row.reason
    assert 1 <= row.num_matched_images <= 4
    assert "retrieval" in result.timings
    _, _, focal = _errors(fountain.model, result, fountain.truth, LEFT_OUT)
    assert focal < 0.01


def test_command_line(fountain, fountain_dir: Path, tmp_path: Path) -> None:
    from p35p_sfm.cli import main

    out = tmp_path / "cli"
    overrides = ["features.max_image_size=400", "features.num_threads=2", "matching.num_threads=2"]
    argv = [
        "register",
        str(fountain.model_dir),
        str(fountain_dir / "images" / LEFT_OUT),
        "--output",
        str(out),
        "--database",
        str(fountain.database),
        *[a for o in overrides for a in ("--set", o)],
    ]
    assert main(argv) == 0
    assert load_model(out / "sparse" / "0").num_reg_images() == 11
    assert _hashes(fountain.model_dir, fountain.database) == fountain.before
    # Writing the output into the input model is refused.
    assert main([*argv[:3], "--output", str(fountain.model_dir)]) == 1


# --------------------------------------------------------------------------- synthetic scenes


def test_synthetic_leave_one_out(tmp_path: Path) -> None:
    """A rendered scene whose images all have different focal lengths; the one at 1.7x the guess is left out.

    (Few points, so that the rendered patches hardly overlap and SIFT matches them well.)
    """
    image_dir = tmp_path / "images"
    truth = render_scene_images(image_dir, num_images=8, width=800, height=600, num_points3D=500, seed=0)
    names = sorted(image.name for image in truth.images.values())
    factors = dict(zip(sorted(truth.images), DEMO_FOCAL_FACTORS))
    left_out = truth.images[next(i for i, f in factors.items() if f == 1.7)].name
    features = FeaturesConfig(max_image_size=800, num_threads=2)
    model, database = _reconstruct(image_dir, [n for n in names if n != left_out], tmp_path, features)
    result = register_images(
        model, database, [image_dir / left_out], features=features, matching=MATCHING, mapper=MAPPER
    )
    print(result.format_table())
    own = evaluate_model(model, truth).summary()
    rotation, centre, focal = _errors(model, result, truth, left_out)
    print(
        f"{left_out}: rotation {rotation:.3f}°, centre {centre:.4f} (model's own median "
        f"{own['center_error_median']:.4f}), focal {100 * focal:.2f} %"
    )
    assert rotation < 0.5
    assert centre < 2 * own["center_error_median"]
    assert focal < 0.01


def test_planar_scene_registers_with_the_right_focal(tmp_path: Path) -> None:
    """Exactly planar 3D points, no database (features extracted for the model images).

    Stock pycolmap (P4Pf, then refinement) is run on the same correspondences and printed
    beside ours (``!`` marks a pose the mapper's inlier rule would reject); it is not asserted on.
    """
    image_dir = tmp_path / "images"
    truth = render_planar_lattice_images(image_dir, num_images=6, width=800, height=600, grid=16)
    new = ["planar_01.png", "planar_03.png"]  # focal 0.6x and 2.5x the default guess
    model = pycolmap.Reconstruction(truth)
    for name in new:
        model.deregister_frame(model.find_image_with_name(name).frame_id)
    features = FeaturesConfig(max_image_size=800, num_threads=2)
    result = register_images(
        model,
        None,
        [image_dir / n for n in new],
        model_image_dir=image_dir,
        features=features,
        matching=MATCHING,
        mapper=MAPPER,
    )
    print(result.format_table())
    for row in result.images:
        measured = measure_registration(row, result.reconstruction, truth, pycolmap.Sim3d(), MAPPER)
        for method in ("register", "ours", "stock", "stock+k"):
            cell = measured[method]
            if "rotation_error_deg" not in cell:
                print(f"{row.name} {method:<8} fail")
                continue
            print(
                f"{row.name} {method:<8} {cell['num_inliers']}{'' if cell['success'] else '!'}/"
                f"{measured['num_correspondences']} inliers, rotation {cell['rotation_error_deg']:.3f}°, "
                f"centre {cell['centre_error']:.4g}, focal {100 * cell['focal_error']:.3g} %"
            )
        assert row.registered, row.reason
        assert measured["register"]["focal_error"] < 0.01
        assert measured["register"]["rotation_error_deg"] < 0.2
        assert measured["ours"]["success"] and measured["ours"]["focal_error"] < 0.01


# --------------------------------------------------------------------------- errors


def test_settings_and_inputs_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="retrieval_num_images"):
        RegisterConfig(retrieval_num_images=0)
    with pytest.raises(ValueError, match="association_max_error"):
        RegisterConfig(association_max_error=0)
    truth = render_planar_lattice_images(tmp_path / "images", num_images=3, width=320, height=240, grid=6)
    image = tmp_path / "images" / "planar_02.png"
    model = model_without(truth, image.name)
    with pytest.raises(PipelineError, match="no images"):
        register_images(model, None, [], model_image_dir=tmp_path / "images")
    with pytest.raises(PipelineError, match="several new images"):
        register_images(model, None, [image, tmp_path / image.name], model_image_dir=tmp_path / "images")
    with pytest.raises(PipelineError, match="database not found"):
        register_images(model, tmp_path / "missing.db", [image])
    with pytest.raises(PipelineError, match="no features for any model image"):
        register_images(model, None, [image])
    elsewhere = [tmp_path / "images" / "planar_00.png", tmp_path / "nowhere.png"]
    result = register_images(model, None, elsewhere)
    assert [r.reason for r in result.images] == ["already in the model", "file not found"]
    assert result.reconstruction.num_reg_images() == 2
