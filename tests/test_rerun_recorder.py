"""The rerun recorder: recordings read back with rerun.chunk.RrdReader."""

from __future__ import annotations

import re
import shutil
from collections import defaultdict
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from rerun.chunk import RrdReader

from p35p_sfm.cli import main as cli_main
from p35p_sfm.events import BundleAdjusted, ImageRegistered, ModelFinished, PointsFiltered
from p35p_sfm.viz import RerunConfig, RerunRecorder, record_model
from p35p_sfm.viz import rerun_recorder as rrec

WIDTH, HEIGHT, FOCAL = 320, 240, 300.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> tuple[pycolmap.Reconstruction, Path]:
    """A 10-image ground-truth model and its images; tracks of 3, so points grow with images."""
    pycolmap.logging.minloglevel = 2
    root = tmp_path_factory.mktemp("scene")
    options = pycolmap.SyntheticDatasetOptions()
    options.camera_width, options.camera_height = WIDTH, HEIGHT
    options.camera_params = [FOCAL, WIDTH / 2, HEIGHT / 2, 0.0]
    options.num_points3D = 300
    options.track_length = 3
    database = pycolmap.Database.open(root / "database.db")
    rec = pycolmap.synthesize_dataset(options, database)
    database.close()
    (root / "images").mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, root / "images")
    return rec, root / "images"


def partial_model(rec: pycolmap.Reconstruction, num_images: int) -> pycolmap.Reconstruction:
    """``rec`` with only its first ``num_images`` images registered, as the mapper would have it."""
    part = pycolmap.Reconstruction(rec)
    for image_id in sorted(rec.images)[num_images:]:
        part.deregister_frame(part.images[image_id].frame_id)
    for point3D_id in list(part.point3D_ids()):
        if part.points3D[point3D_id].track.length() < 2:
            part.delete_point3D(point3D_id)
    return part


def registered_event(part: pycolmap.Reconstruction, image_id: int) -> ImageRegistered:
    """An event for ``image_id`` whose tried matches are its observations plus two outliers."""
    image = part.images[image_id]
    xy = np.array([p.xy for p in image.get_observation_points2D()]).reshape(-1, 2)
    xy = np.vstack([xy, [[10.0, 10.0], [20.0, 30.0]]])
    mask = np.r_[np.ones(len(xy) - 2, bool), False, False]
    focal = part.cameras[image.camera_id].mean_focal_length()
    return ImageRegistered(part, image_id, xy, mask, focal, "p35p")


def read_recording(path: Path) -> dict[str, list[tuple[int | None, dict]]]:
    """Entity path -> [(registration step or None if static, {component: value})] in log order."""
    rows: dict[str, list[tuple[int | None, dict]]] = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        entity = batch.schema.metadata[b"rerun:entity_path"].decode()
        data = {
            field.name: batch.column(field.name).to_pylist()
            for field in batch.schema
            if field.metadata and field.metadata.get(b"rerun:kind") == b"data"
        }
        steps = (
            batch.column(rrec.TIMELINE).to_pylist() if rrec.TIMELINE in batch.schema.names else [None] * batch.num_rows
        )
        for row, step in enumerate(steps):
            rows[entity].append((step, {name: values[row] for name, values in data.items()}))
    for entity_rows in rows.values():
        entity_rows.sort(key=lambda r: -1 if r[0] is None else r[0])
    return rows


def camera_first_steps(rows: dict) -> dict[str, int]:
    """First step at which each camera entity logged its pose."""
    steps = {}
    for entity in rows:
        if entity.rsplit("/", 1)[0] == "/" + rrec.CAMERAS:
            steps[entity] = min(step for step, _ in values(rows, entity, "Transform3D:translation"))
    return steps


def values(rows: dict, entity: str, component: str) -> list[tuple[int, object]]:
    return [(step, data[component]) for step, data in rows[entity] if data.get(component) is not None]


def with_pose(rec: pycolmap.Reconstruction, image_id: int, cam_from_world: pycolmap.Rigid3d) -> pycolmap.Reconstruction:
    """A copy of ``rec`` where ``image_id`` has the pose ``cam_from_world``."""
    copy = pycolmap.Reconstruction(rec)
    image = copy.images[image_id]
    image.frame.set_cam_from_world(image.camera_id, cam_from_world)
    return copy


def run_incremental(
    rec: pycolmap.Reconstruction, image_dir: Path | None, config: RerunConfig
) -> list[pycolmap.Reconstruction]:
    """Feed the recorder a 10-image run, with a global BA at step 5 that moves image 2.

    Returns the model after each step.
    """
    ids = sorted(rec.images)
    models = []
    with RerunRecorder(config, image_dir) as recorder:
        for k, image_id in enumerate(ids, start=1):
            part = partial_model(rec, k)
            recorder(registered_event(part, image_id))
            recorder(BundleAdjusted(part, "local"))
            if k == 5:
                pose = part.images[ids[1]].cam_from_world()
                moved = pycolmap.Rigid3d(pose.rotation, pose.translation + np.array([0.5, 0, 0]))
                part = with_pose(part, ids[1], moved)
                rec = with_pose(rec, ids[1], moved)  # the later steps keep the new pose
                recorder(BundleAdjusted(part, "global"))
            recorder(PointsFiltered(part, 0))
            models.append(part)
        recorder(ModelFinished(models[-1], 0))
    return models


def test_incremental_recording(scene, tmp_path: Path) -> None:
    rec, image_dir = scene
    path = tmp_path / "run.rrd"
    models = run_incremental(rec, image_dir, RerunConfig(path=path, image_max_size=160))
    assert path.is_file()
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind
    rows = read_recording(path)

    names = [rec.images[i].name for i in sorted(rec.images)]
    expected = {
        rrec.WORLD,
        rrec.POINTS,
        rrec.NEW_IMAGE,
        rrec.NEW_INLIERS,
        rrec.NEW_OUTLIERS,
        rrec.NUM_REGISTERED,
        rrec.NUM_POINTS,
        rrec.MEAN_ERROR,
        rrec.LOG,
    }
    expected |= {rrec.camera_entity(n) for n in names} | {rrec.focal_entity(n) for n in names}
    expected |= {rrec.camera_entity(n) + "/image" for n in names}
    assert expected <= {e.lstrip("/") for e in rows}

    # One new camera per step; latest-at semantics keep the others visible.
    appear = camera_first_steps(rows)
    for k in range(1, 11):
        assert sum(step <= k for step in appear.values()) == k
    # Only the camera the global BA moved was logged again: O(n) poses, not O(n^2).
    poses = {e: values(rows, e, "Transform3D:translation") for e in appear}
    assert sorted(len(p) for p in poses.values()) == [1] * 9 + [2]
    moved = poses["/" + rrec.camera_entity(names[1])]
    assert [step for step, _ in moved] == [2, 5]

    # One camera pose against the model.
    image = models[-1].images[sorted(rec.images)[6]]
    entity = "/" + rrec.camera_entity(image.name)
    ((_, translation),) = values(rows, entity, "Transform3D:translation")
    ((_, quaternion),) = values(rows, entity, "Transform3D:quaternion")
    np.testing.assert_allclose(translation[0], image.cam_from_world().translation, atol=1e-5)
    np.testing.assert_allclose(quaternion[0], image.cam_from_world().rotation.quat, atol=1e-6)
    (step, K), *_ = values(rows, entity + "/image", "Pinhole:image_from_camera")
    # Downscaled by 160 / 320; rerun stores the matrix column-major.
    np.testing.assert_allclose(
        np.reshape(K[0], (3, 3)).T,
        [[FOCAL / 2, 0, WIDTH / 4], [0, FOCAL / 2, HEIGHT / 4], [0, 0, 1]],
    )
    assert values(rows, entity + "/image", "Pinhole:resolution")[0][1] == [[WIDTH / 2, HEIGHT / 2]]
    assert len(values(rows, entity + "/image", "EncodedImage:blob")) == 1

    # Points: one snapshot per registration, plus the global BA and the finished model.
    snapshots = values(rows, "/" + rrec.POINTS, "Points3D:positions")
    by_step = {step: len(xyz) for step, xyz in snapshots}  # the last snapshot of a step wins
    assert by_step == {k: models[k - 1].num_points3D() for k in range(1, 11)}
    assert len(snapshots) == 12
    colors = np.array(values(rows, "/" + rrec.POINTS, "Points3D:colors")[-1][1])
    grey = int.from_bytes(bytes(rrec._UNKNOWN_POINT_COLOR + (255,)), "big")
    assert np.mean(colors != grey) > 0.9  # coloured from the images

    # The newest image's matches: its observations green, the two extra red.
    inliers = dict(values(rows, "/" + rrec.NEW_INLIERS, "Points2D:positions"))
    outliers = dict(values(rows, "/" + rrec.NEW_OUTLIERS, "Points2D:positions"))
    assert len(inliers[7]) == models[6].images[image.image_id].num_points3D
    np.testing.assert_allclose(outliers[7], [[5.0, 5.0], [10.0, 15.0]])  # scaled by 1/2

    series = values(rows, "/" + rrec.NUM_REGISTERED, "Scalars:scalars")
    registered = {step: v[0] for step, v in series}
    assert registered == {k: k for k in range(1, 11)}
    focal = values(rows, "/" + rrec.focal_entity(names[3]), "Scalars:scalars")
    assert focal == [(4, [FOCAL])]


def test_point_cap_and_interval(scene, tmp_path: Path) -> None:
    rec, _ = scene
    path = tmp_path / "capped.rrd"
    run_incremental(rec, None, RerunConfig(path=path, max_points=50, points_interval=3))
    snapshots = values(read_recording(path), "/" + rrec.POINTS, "Points3D:positions")
    # Every third step (3, 6, 9), the global BA at 5 and the finished model at 10.
    assert [step for step, _ in snapshots] == [3, 5, 6, 9, 10]
    assert all(len(xyz) == 50 for _, xyz in snapshots)


def test_record_model_and_cli(scene, tmp_path: Path) -> None:
    rec, image_dir = scene
    rec = pycolmap.Reconstruction(rec)
    rec.extract_colors_for_all_images(str(image_dir))
    path = record_model(rec, image_dir, tmp_path / "model.rrd", RerunConfig(max_points=120))
    rows = read_recording(path)
    appear = camera_first_steps(rows)
    assert sorted(appear.values()) == list(range(1, rec.num_reg_images() + 1))
    ((step, xyz),) = values(rows, "/" + rrec.POINTS, "Points3D:positions")
    assert step == 1 and len(xyz) == 120

    model_dir = tmp_path / "sparse"
    model_dir.mkdir()
    rec.write(model_dir)
    cli_path = tmp_path / "cli.rrd"
    assert cli_main(["view", str(model_dir), "--rrd", str(cli_path), "--images", str(image_dir)]) == 0
    assert len(camera_first_steps(read_recording(cli_path))) == rec.num_reg_images()
    assert cli_main(["view", str(tmp_path / "missing"), "--rrd", str(tmp_path / "no.rrd")]) == 1


def test_failed_run_writes_nothing(scene, tmp_path: Path) -> None:
    rec, _ = scene
    path = tmp_path / "failed.rrd"
    with pytest.raises(RuntimeError):
        with RerunRecorder(RerunConfig(path=path)) as recorder:
            recorder(registered_event(partial_model(rec, 1), sorted(rec.images)[0]))
            raise RuntimeError("mapper crashed")
    assert list(tmp_path.iterdir()) == []


def test_needs_a_destination() -> None:
    with pytest.raises(ValueError):
        RerunRecorder(RerunConfig(path=None, spawn=False))


def test_new_model_and_deregistered_image(scene, tmp_path: Path) -> None:
    rec, _ = scene
    ids = sorted(rec.images)
    path = tmp_path / "two.rrd"
    with RerunRecorder(RerunConfig(path=path)) as recorder:
        for k in range(1, 4):
            recorder(registered_event(partial_model(rec, k), ids[k - 1]))
        # The mapper drops the second image again: its camera disappears.
        part = partial_model(rec, 3)
        part.deregister_frame(part.images[ids[1]].frame_id)
        recorder(BundleAdjusted(part, "global"))
        recorder(ModelFinished(part, 0))
        recorder(registered_event(partial_model(rec, 4), ids[3]))
    rows = read_recording(path)
    dropped = "/" + rrec.camera_entity(rec.images[ids[1]].name)
    assert values(rows, dropped, "Clear:is_recursive") == [(3, [True])]
    assert values(rows, "/" + rrec.CAMERAS, "Clear:is_recursive") == [(4, [True])]
    assert values(rows, "/" + rrec.POINTS, "Clear:is_recursive") == [(4, [True])]
    assert camera_first_steps(rows)["/" + rrec.camera_entity(rec.images[ids[3]].name)] == 4


def test_entity_paths_escape_image_names() -> None:
    assert rrec.camera_entity("sub dir/a.jpg") == "world/cameras/sub\\ dir\\/a.jpg"
    assert rrec.focal_entity("a.jpg") == "stats/focal/a.jpg"


#: The one table of the recording's entities, which the recorder's docstring points at.
USAGE = Path(__file__).resolve().parents[1] / "docs" / "usage.md"


def documented_entities() -> dict[str, set[str]]:
    """The entity table of docs/usage.md: entity path (``<name>`` for an image) -> archetypes."""
    lines = USAGE.read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| entity path |"))
    table: dict[str, set[str]] = {}
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        paths, archetypes = (cell.strip() for cell in line.strip("|").split("|")[:2])
        for path in re.findall(r"`([^`]+)`", paths):
            table[path] = {name.strip() for name in archetypes.split(",")}
    return table


def logged_entities(path: Path) -> dict[str, set[str]]:
    """Entity path -> the archetypes the recording at ``path`` logged there (rerun's own left out)."""
    found: dict[str, set[str]] = defaultdict(set)
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        entity = batch.schema.metadata[b"rerun:entity_path"].decode().lstrip("/")
        for field in batch.schema:
            if field.metadata and field.metadata.get(b"rerun:kind") == b"data":
                found[entity].add(field.name.split(":", 1)[0])
    found.pop("__properties", None)  # rerun's recording properties, not the recorder's
    return found


def test_entity_table_in_the_docs_is_what_the_recorder_logs(scene, tmp_path: Path) -> None:
    rec, image_dir = scene
    ids = sorted(rec.images)
    # Every image's file but the fourth's, so that a newest image without a picture occurs too.
    images = tmp_path / "images"
    images.mkdir()
    for image_id in ids[:3]:
        shutil.copy(image_dir / rec.images[image_id].name, images)
    path = tmp_path / "all.rrd"
    with RerunRecorder(RerunConfig(path=path), images) as recorder:
        for k in range(1, 4):
            recorder(registered_event(partial_model(rec, k), ids[k - 1]))
        part = partial_model(rec, 3)
        part.deregister_frame(part.images[ids[1]].frame_id)  # its camera is cleared
        recorder(BundleAdjusted(part, "global"))
        sigmas = {part.images[i].camera_id: 1.5 for i in part.reg_image_ids()}
        recorder(ModelFinished(part, 0, sigmas))
        recorder(registered_event(partial_model(rec, 4), ids[3]))  # a second model starts

    documented = documented_entities()
    patterns = {
        entry: re.compile(re.escape(entry).replace(re.escape("<name>"), r"(?:[^/\\]|\\.)+") + "$")
        for entry in documented
    }
    seen: dict[str, set[str]] = defaultdict(set)
    for entity, archetypes in logged_entities(path).items():
        matches = [entry for entry, pattern in patterns.items() if pattern.match(entity)]
        assert len(matches) == 1, f"{entity} matches {matches} in {USAGE.name}'s entity table"
        (entry,) = matches
        assert archetypes <= documented[entry], f"{entity} logs {archetypes}, the table says {documented[entry]}"
        seen[entry] |= archetypes
    assert seen == documented, f"in {USAGE.name}'s entity table but never logged"
    # The recorder's own path constants are the table's.
    constants = {rrec.WORLD, rrec.POINTS, rrec.CAMERAS, rrec.NEW_IMAGE, rrec.NEW_INLIERS, rrec.NEW_OUTLIERS}
    constants |= {rrec.NUM_REGISTERED, rrec.NUM_POINTS, rrec.MEAN_ERROR, rrec.LOG}
    constants |= {rrec.FOCAL + "/<name>", rrec.FOCAL_SIGMA + "/<name>", rrec.CAMERAS + "/<name>"}
    constants.add(rrec.CAMERAS + "/<name>/image")
    assert constants == set(documented)
