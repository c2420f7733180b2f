"""Honest focal lengths on narrow views (issue 28): the distortion prior's physical scale, and σ_f
on synthetic far views (a zoomed view of a distant wall among wide views of the same scene).

The scenes are built directly as models (exact tracks, Gaussian noise, principal points off the
centre but held there, as the mapper holds them) and adjusted from the truth with our priors:
what the adjustment and σ_f make of them, without the mapper's path in between.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pycolmap
import pytest

from p35p_sfm.mapper import MapperConfig
from p35p_sfm.mapper.priors import adjust_with_priors, distortion_prior_sigmas
from p35p_sfm.mapper.uncertainty import focal_sigmas

WIDTH, HEIGHT = 1024, 768
FAR = 7  # the far view's image and camera id


@dataclasses.dataclass
class FarScene:
    zoom: float = 2.4  # the far view's focal over the others' typical one
    relief: float = 0.05  # depth spread of the wall (m; the wall is 10 m away, the far view 40 m)
    wall_only: bool = True  # the far view sees only the wall (else also the nearer structure)
    far_k1: float = -0.05
    far_principal_offset: tuple[float, float] = (20.0, -15.0)
    noise: float = 1.0
    shared: float = 0.3  # share of the wall's points each wide view sees too


def _look_at(centre: np.ndarray, target: np.ndarray) -> pycolmap.Rigid3d:
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross((0.0, -1.0, 0.0), z)
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(z, x), z])
    return pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)


def far_scene(seed: int, scene: FarScene) -> tuple[pycolmap.Reconstruction, pycolmap.Reconstruction]:
    """(model to adjust, ground truth): six wide views of a wall with structure before it, and one
    narrow view (camera :data:`FAR`) from four times as far, zoomed onto the wall."""
    rng = np.random.default_rng(seed)
    f0 = 1.2 * max(WIDTH, HEIGHT)
    wall_x = rng.uniform(-6, 6, 300)
    wall = np.column_stack([1 + wall_x, 0.5 + rng.uniform(-4.5, 4.5, 300), 10 + scene.relief * rng.normal(size=300)])
    near = np.column_stack([rng.uniform(-4, 4, 600), rng.uniform(-3, 3, 600), 10 + 0.02 * rng.normal(size=600)])
    box = np.column_stack([rng.uniform(-3, 3, 300), rng.uniform(-2, 2, 300), rng.uniform(5, 9, 300)])
    points = np.vstack([near, box, wall])
    views = []
    for i in range(6):
        centre = np.array([-3 + 1.2 * i, rng.uniform(-0.5, 0.5), rng.uniform(-2, 0)])
        target = np.array([0, 0, 9.0]) + rng.normal(scale=0.3, size=3)
        views.append((centre, target, f0 * rng.uniform(0.8, 1.2), rng.uniform(-0.08, 0.04), rng.uniform(-10, 10, 2)))
    far = (np.array([0.5, 0.2, -30.0]), np.array([1.0, 0.5, 10.0]), f0 * scene.zoom, scene.far_k1)
    views.append((*far, np.array(scene.far_principal_offset)))
    model, truth = pycolmap.Reconstruction(), pycolmap.Reconstruction()
    for idx, (centre, target, focal, k1, offset) in enumerate(views, start=1):
        params = [focal, WIDTH / 2 + offset[0], HEIGHT / 2 + offset[1], k1]
        for rec in (model, truth):
            camera = pycolmap.Camera(camera_id=idx, model="SIMPLE_RADIAL", width=WIDTH, height=HEIGHT, params=params)
            rec.add_camera_with_trivial_rig(camera)
            image = pycolmap.Image(name=f"{idx:02d}", camera_id=idx, image_id=idx)
            rec.add_image_with_trivial_frame(image, _look_at(centre, target))
    tracks, observed = [], {idx: [] for idx in truth.images}
    for point_idx, xyz in enumerate(points):
        on_wall = point_idx >= len(near) + len(box)
        track = []
        for idx, image in truth.images.items():
            if idx == FAR and scene.wall_only and not on_wall:
                continue
            if idx != FAR and on_wall and rng.uniform() > scene.shared:
                continue
            in_camera = image.cam_from_world() * xyz
            if in_camera[2] <= 0:
                continue
            uv = np.asarray(image.camera.img_from_cam(in_camera)).ravel()
            if 0 <= uv[0] < WIDTH and 0 <= uv[1] < HEIGHT:
                track.append((idx, len(observed[idx])))
                observed[idx].append(uv + scene.noise * rng.normal(size=2))
        if len(track) >= 2:
            tracks.append((xyz, track))
        else:  # a single observation is no track: forget it
            for idx, _ in track:
                observed[idx].pop()
    for idx, uvs in observed.items():
        model.images[idx].points2D = pycolmap.Point2DList([pycolmap.Point2D(uv) for uv in uvs])
    for xyz, elements in tracks:
        track = pycolmap.Track()
        for idx, point2D_idx in elements:
            track.add_element(idx, point2D_idx)
        model.add_point3D(xyz, track)
    for camera in model.cameras.values():  # held at the centre, as the mapper holds it
        params = np.array(camera.params)
        params[1:3] = (WIDTH / 2, HEIGHT / 2)
        camera.params = params
    return model, truth


def _far_view_outcomes(scene: FarScene, config: MapperConfig, seeds: range) -> list[dict[str, float | bool]]:
    """Per seed: the far view's relative focal error, σ_f / f, whether 3 σ_f covers the error,
    and the coverage of the six wide views."""
    outcomes = []
    for seed in seeds:
        model, truth = far_scene(seed, scene)
        adjust_with_priors(model, dataclasses.replace(config, num_threads=1))
        sigmas = focal_sigmas(model, dataclasses.replace(config, num_threads=1))
        errors = {i: model.cameras[i].params[0] / truth.cameras[i].params[0] - 1 for i in truth.cameras}
        focal = model.cameras[FAR].params[0]
        sigma = sigmas.get(FAR, 0.0)
        outcomes.append(
            {
                "error": errors[FAR],
                "k1": model.cameras[FAR].params[3],
                "sigma_ratio": sigma / focal,
                "covered": abs(errors[FAR]) * truth.cameras[FAR].params[0] <= 3 * sigma,
                "flagged": sigma / focal > config.focal_sigma_flag_ratio,
                "wide_covered": sum(
                    abs(errors[i]) * truth.cameras[i].params[0] <= 3 * sigmas.get(i, 0.0) for i in range(1, FAR)
                ),
            }
        )
    return outcomes


# --------------------------------------------------------------------------- the prior's scale


@pytest.mark.parametrize("zoom", [1.0, 2.0, 4.0])
def test_distortion_prior_allows_a_corner_displacement_not_a_fixed_k1(zoom: float) -> None:
    config = MapperConfig()
    focal = zoom * 1.2 * max(WIDTH, HEIGHT)
    corner = 0.5 * np.hypot(WIDTH, HEIGHT) / focal  # normalised radius of the corner
    camera = pycolmap.Camera(model="RADIAL", width=WIDTH, height=HEIGHT, params=[focal, 512, 384, 0, 0])
    sigmas = distortion_prior_sigmas(camera, [3, 4], config)
    # A wide field keeps σ_0; a narrow one may take the corner displacement a long lens has.
    assert sigmas[3] == pytest.approx(
        max(config.ba_distortion_prior_sigma, config.ba_distortion_corner_sigma / corner**2)
    )
    assert sigmas[4] == pytest.approx(
        max(config.ba_distortion_prior_sigma, config.ba_distortion_corner_sigma / corner**4)
    )
    assert (sigmas[3] > config.ba_distortion_prior_sigma) == (zoom >= 2)
    # The displacement at the corner it allows (1 σ, share of the corner radius) is never below
    # ba_distortion_corner_sigma, and the plain σ_0 is kept for terms that are not radial.
    assert sigmas[3] * corner**2 >= config.ba_distortion_corner_sigma - 1e-12
    opencv = pycolmap.Camera(model="OPENCV", width=WIDTH, height=HEIGHT, params=[focal, focal, 512, 384, 0, 0, 0, 0])
    assert distortion_prior_sigmas(opencv, [6, 7], config) == {6: 0.1, 7: 0.1}
    off = dataclasses.replace(config, ba_distortion_corner_sigma=0.0)
    assert distortion_prior_sigmas(camera, [3, 4], off) == {3: 0.1, 4: 0.1}


# --------------------------------------------------------------------------- far views


def test_far_wall_view_focal_no_longer_bent_by_its_distortion_prior() -> None:
    """A view zoomed 2.4× onto a distant, nearly flat wall. With a fixed σ on k1 (the prior before:
    the corner scale off) its focal is pulled along with its k1 (seeds 0–5: focal −29, +6, −38,
    −15, −1, −41 %, k1 −0.12 and −0.14 where the focal is −29 and −38 %; 3 σ_f covers 4 of 6). On
    the corner scale k1 takes what the held principal point and the wall's flatness leave to it
    and the focal moves less (median |error| 14 % against 22 %): 3 σ_f covers 5 of 6, and every
    error above 5 % is flagged (σ_f / f ≥ 12 %)."""
    scene, seeds = FarScene(), range(6)
    before = _far_view_outcomes(scene, MapperConfig(ba_distortion_corner_sigma=0.0), seeds)
    after = _far_view_outcomes(scene, MapperConfig(), seeds)
    assert sum(o["covered"] for o in before) <= 4
    assert sum(o["covered"] for o in after) >= 5
    assert np.median([abs(o["error"]) for o in after]) < 0.75 * np.median([abs(o["error"]) for o in before])
    for outcome in after:
        assert outcome["flagged"] or abs(outcome["error"]) <= 0.05
        assert outcome["wide_covered"] >= 5


def test_focal_sigma_covers_synthetic_far_views() -> None:
    """A 4× zoomed view from four times as far (wall and the structure before it in view): σ_f
    covers the truth (3 σ) on ≥ 90 % of all images, and every far-view error above 5 % is flagged."""
    scene = FarScene(zoom=4.0, relief=0.0, wall_only=False)
    outcomes = _far_view_outcomes(scene, MapperConfig(), range(6))
    covered = sum(o["covered"] + o["wide_covered"] for o in outcomes)
    assert covered >= 0.9 * 7 * len(outcomes)
    for outcome in outcomes:
        assert outcome["flagged"] or abs(outcome["error"]) <= 0.05


def test_a_view_whose_focal_is_not_defined_keeps_every_sigma() -> None:
    """A flat wall seen head-on from far trades focal against depth exactly: the covariance of the
    whole model used to be undefined (every σ_f lost, nothing flagged). Now that view is flagged
    and the wide views keep their σ_f."""
    scene = FarScene(zoom=2.4, relief=0.02)
    outcomes = _far_view_outcomes(scene, MapperConfig(), range(1, 2))  # before: +35 %, no σ_f at all
    assert outcomes[0]["flagged"]
    assert outcomes[0]["wide_covered"] == 6
