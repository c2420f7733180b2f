"""Drop-ins with pycolmap's signatures: our mapper where ``pycolmap.incremental_mapping`` is called.

:func:`incremental_mapping` takes the arguments of ``pycolmap.incremental_mapping`` (4.2.1),
maps the database's images with P3.5P registration of every image whose focal length is not
trusted, writes ``output_path/<k>/`` as pycolmap does and returns the same dictionary; hloc's
``reconstruction.main`` can call it in pycolmap's place (docs/pycolmap-and-hloc.md).

pycolmap's options are translated by :func:`mapper_config_from_options`: every field of
``IncrementalPipelineOptions`` is either honoured (mapped onto :class:`MapperConfig`, or onto
the run: ``image_names``, ``fix_existing_frames``, ``constant_cameras``) or, where our mapper
has no such behaviour, refused with an error naming it when it is set. A field left at
pycolmap's default takes our default (``MapperConfig``), which is tuned for P3.5P registration;
``FIELDS`` lists what each field does here.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pycolmap

from .errors import PipelineError
from .events import Event, ImageRegistered
from .io import atomic_outputs, load_model
from .mapper import MapperConfig, run_mapper

logger = logging.getLogger(__name__)

Options = Mapping[str, Any] | pycolmap.IncrementalPipelineOptions | None


def _positive_or_default(value: int) -> int | None:
    """pycolmap's iteration limits: -1 means its own default, so ours stays."""
    return value if value > 0 else None


def _seed(value: int) -> int | None:
    """pycolmap's ``random_seed`` -1 means 'seeded from the clock'; ours is always seeded (0)."""
    return value if value >= 0 else None


#: What each ``IncrementalPipelineOptions`` field (dotted for the nested ``mapper`` and
#: ``triangulation`` options) does here: ``"config"`` (a MapperConfig field, with a
#: conversion), ``"run"`` (an argument of the run itself), ``"copy"`` (pycolmap overwrites it
#: from the top-level field of the same meaning, so it must agree with that one), ``"refused"``
#: (no such behaviour here: an error when set).
FIELDS: dict[str, tuple[str, Any]] = {
    "min_num_matches": ("config", "min_num_matches"),
    "ignore_watermarks": ("refused", "watermark flags of two-view geometries are not read"),
    "multiple_models": ("config", "multiple_models"),
    "max_num_models": ("config", "max_num_models"),
    # Later models are built from images no model holds: models never overlap.
    "max_model_overlap": ("run", "models share no images, within any maximum"),
    "min_model_size": ("config", "min_model_size"),
    "init_image_id1": ("refused", "the initial pair is chosen by its focal-length evidence"),
    "init_image_id2": ("refused", "the initial pair is chosen by its focal-length evidence"),
    "init_num_trials": ("config", "init_num_trials"),
    "structure_less_registration_fallback": ("config", "structure_less_fallback"),
    "structure_less_registration_only": (
        "refused",
        "images register from 3D points first, from 2D-2D matches only as the fallback",
    ),
    "extract_colors": ("config", "extract_colors"),
    "num_threads": ("config", "num_threads"),
    "random_seed": ("config", ("seed", _seed)),
    "min_focal_length_ratio": ("config", "min_focal_ratio"),
    "max_focal_length_ratio": ("config", "max_focal_ratio"),
    "max_extra_param": ("config", "max_extra_param"),
    "ba_refine_focal_length": ("config", "ba_refine_focal_length"),
    "ba_refine_principal_point": ("config", "ba_refine_principal_point"),
    "ba_refine_extra_params": ("config", "ba_refine_extra_params"),
    "ba_refine_sensor_from_rig": ("refused", "rigs of several cameras are not supported"),
    "ba_min_num_residuals_for_cpu_multi_threading": ("refused", "threads follow num_threads"),
    "ba_local_function_tolerance": ("refused", "local adjustments stop on the gradient (as pycolmap's default)"),
    "ba_local_max_num_iterations": ("config", ("ba_local_max_num_iterations", _positive_or_default)),
    "ba_global_frames_ratio": ("config", "ba_global_images_ratio"),
    "ba_global_points_ratio": ("config", "ba_global_points_ratio"),
    "ba_global_frames_freq": ("config", "ba_global_images_freq"),
    "ba_global_points_freq": ("config", "ba_global_points_freq"),
    "ba_global_function_tolerance": ("refused", "see mapper.ba_global_growth_function_tolerance (config=)"),
    "ba_global_max_num_iterations": ("config", ("ba_global_max_num_iterations", _positive_or_default)),
    "ba_local_max_refinements": ("config", "ba_local_max_refinements"),
    "ba_local_max_refinement_change": ("config", "ba_local_max_refinement_change"),
    "ba_global_max_refinements": ("config", "ba_global_max_refinements"),
    "ba_global_max_refinement_change": ("config", "ba_global_max_refinement_change"),
    "ba_use_gpu": ("refused", "bundle adjustment runs on the CPU (Ceres)"),
    "ba_gpu_index": ("refused", "bundle adjustment runs on the CPU (Ceres)"),
    "ba_local_backend": ("refused", "bundle adjustment is Ceres with our intrinsics priors"),
    "ba_global_backend": ("refused", "bundle adjustment is Ceres with our intrinsics priors"),
    "use_prior_position": ("refused", "position priors (GPS) are not used"),
    "use_robust_loss_on_prior_position": ("refused", "position priors (GPS) are not used"),
    "prior_position_loss_scale": ("refused", "position priors (GPS) are not used"),
    "snapshot_path": ("refused", "no snapshots while mapping"),
    "snapshot_frames_freq": ("refused", "no snapshots while mapping"),
    "image_path": ("run", "must agree with the image_path argument"),
    "image_names": ("run", "only these database images are mapped"),
    "load_all_images": ("refused", "images without verified matches are never loaded"),
    "fix_existing_frames": ("run", "with input_path: the model's poses stay fixed"),
    "constant_rigs": ("refused", "rigs of several cameras are not supported"),
    "constant_cameras": ("run", "these cameras' intrinsics stay fixed in every adjustment"),
    "max_runtime_seconds": ("refused", "no time limit"),
    "mapper.init_min_num_inliers": ("config", "init_min_num_inliers"),
    "mapper.init_max_error": ("config", "init_max_error"),
    "mapper.init_max_forward_motion": ("config", "init_max_forward_motion"),
    "mapper.init_min_tri_angle": ("config", "init_min_tri_angle"),
    "mapper.init_max_reg_trials": ("config", "init_max_reg_trials"),
    "mapper.abs_pose_max_error": ("config", "abs_pose_max_error"),
    "mapper.abs_pose_min_num_inliers": ("config", "abs_pose_min_num_inliers"),
    "mapper.abs_pose_min_inlier_ratio": ("config", "abs_pose_min_inlier_ratio"),
    "mapper.abs_pose_refine_focal_length": ("refused", "P3.5P always estimates an untrusted focal length"),
    "mapper.abs_pose_refine_extra_params": ("refused", "registration keeps distortion; adjustments refine it"),
    "mapper.ba_local_num_images": ("config", "ba_local_num_images"),
    "mapper.ba_local_min_tri_angle": ("refused", "local adjustments choose points by track length"),
    "mapper.ba_global_ignore_redundant_points3D": ("refused", "global adjustments use every point"),
    "mapper.ba_global_prune_points_min_coverage_gain": ("refused", "global adjustments use every point"),
    "mapper.min_focal_length_ratio": ("copy", "min_focal_length_ratio"),
    "mapper.max_focal_length_ratio": ("copy", "max_focal_length_ratio"),
    "mapper.max_extra_param": ("copy", "max_extra_param"),
    "mapper.filter_max_reproj_error": ("config", "filter_max_reproj_error"),
    "mapper.filter_min_tri_angle": ("config", "filter_min_tri_angle"),
    "mapper.max_reg_trials": ("config", "max_reg_trials"),
    "mapper.fix_existing_frames": ("copy", "fix_existing_frames"),
    "mapper.constant_rigs": ("copy", "constant_rigs"),
    "mapper.constant_cameras": ("copy", "constant_cameras"),
    "mapper.num_threads": ("copy", "num_threads"),
    "mapper.random_seed": ("copy", "random_seed"),
    "mapper.image_selection_method": ("refused", "the next image is pycolmap's default choice"),
    "triangulation.max_transitivity": ("refused", "triangulation uses pycolmap's default transitivity"),
    "triangulation.create_max_angle_error": ("config", "tri_create_max_angle_error"),
    "triangulation.continue_max_angle_error": ("config", "tri_continue_max_angle_error"),
    "triangulation.merge_max_reproj_error": ("config", "tri_merge_max_reproj_error"),
    "triangulation.complete_max_reproj_error": ("config", "tri_complete_max_reproj_error"),
    "triangulation.complete_max_transitivity": ("refused", "triangulation uses pycolmap's default transitivity"),
    "triangulation.re_max_angle_error": ("refused", "retriangulation uses pycolmap's defaults"),
    "triangulation.re_min_ratio": ("refused", "retriangulation uses pycolmap's defaults"),
    "triangulation.re_max_trials": ("refused", "retriangulation uses pycolmap's defaults"),
    "triangulation.min_angle": ("config", "tri_min_angle"),
    "triangulation.ignore_two_view_tracks": ("config", "tri_ignore_two_view_tracks"),
    "triangulation.min_focal_length_ratio": ("copy", "min_focal_length_ratio"),
    "triangulation.max_focal_length_ratio": ("copy", "max_focal_length_ratio"),
    "triangulation.max_extra_param": ("copy", "max_extra_param"),
    "triangulation.random_seed": ("copy", "random_seed"),
}


def flatten_options(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested options (``todict()`` form) as dotted field → value: ``mapper.init_max_error``."""
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            flat.update(flatten_options(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _pycolmap_options(options: Options) -> tuple[dict[str, Any], set[str]]:
    """Every field's value (flattened) and the fields the caller set.

    A dict sets the keys it holds; an ``IncrementalPipelineOptions`` object sets the fields
    that differ from pycolmap's defaults (an object cannot tell a default set on purpose).
    """
    defaults = flatten_options(pycolmap.IncrementalPipelineOptions().todict())
    if options is None:
        return defaults, set()
    if isinstance(options, pycolmap.IncrementalPipelineOptions):
        values = flatten_options(options.todict())
        return values, {key for key, value in values.items() if value != defaults[key]}
    if not isinstance(options, Mapping):
        raise TypeError(f"options must be a dict or pycolmap.IncrementalPipelineOptions, not {type(options).__name__}")
    given = flatten_options(options)
    unknown = sorted(key for key in given if key not in defaults)
    if unknown:
        raise ValueError(f"unknown IncrementalPipelineOptions field(s): {', '.join(unknown)}")
    try:  # pycolmap checks the types
        values = flatten_options(pycolmap.IncrementalPipelineOptions(dict(options)).todict())
    except (TypeError, ValueError, AttributeError, RuntimeError) as error:
        raise ValueError(f"invalid IncrementalPipelineOptions: {error}") from None
    return values, set(given)


@dataclasses.dataclass(frozen=True)
class MappingRun:
    """What :func:`incremental_mapping` hands the mapper: its config and the run's arguments."""

    config: MapperConfig
    image_names: frozenset[str] = frozenset()
    fix_existing_frames: bool = False
    constant_camera_ids: frozenset[int] = frozenset()


def mapper_config_from_options(options: Options, base: MapperConfig | None = None) -> MappingRun:
    """Our mapper's settings from pycolmap's ``IncrementalPipelineOptions`` (or its dict form).

    Args:
        options: as ``pycolmap.incremental_mapping`` takes them; None: all defaults.
        base: our settings for everything the options leave at pycolmap's default.

    Raises:
        ValueError: an unknown field, a refused field that is set (naming both), a nested copy
            (``mapper.num_threads``, ...) that disagrees with its top-level field, or values
            our mapper rejects.
    """
    values, given = _pycolmap_options(options)
    changes: dict[str, Any] = {}
    for key in sorted(given):
        kind, target = FIELDS.get(key, ("refused", "not known to this version of p35p_sfm"))
        if kind == "refused":
            raise ValueError(f"IncrementalPipelineOptions.{key} is not supported by p35p_sfm: {target}")
        if kind == "copy" and values[key] != values[target]:
            raise ValueError(
                f"IncrementalPipelineOptions.{key} = {values[key]!r} disagrees with {target} = {values[target]!r}: "
                f"pycolmap overwrites {key} from {target}, so set {target}"
            )
        if kind == "config":
            name, convert = target if isinstance(target, tuple) else (target, None)
            value = values[key] if convert is None else convert(values[key])
            if value is not None:
                changes[name] = value
    try:
        config = dataclasses.replace(base or MapperConfig(), **changes)
    except ValueError as error:
        raise ValueError(f"invalid mapper options: {error}") from None
    return MappingRun(
        config=config,
        image_names=frozenset(values["image_names"]),
        fix_existing_frames=bool(values["fix_existing_frames"]),
        constant_camera_ids=frozenset(int(i) for i in values["constant_cameras"]),
    )


class _Callbacks:
    """Observer calling pycolmap's two callbacks at pycolmap's moments: once per initial pair
    (after both of its images joined), once per next image registered."""

    def __init__(self, initial_pair: Callable[[], None] | None, next_image: Callable[[], None] | None) -> None:
        self.initial_pair = initial_pair
        self.next_image = next_image
        self._pair_images = 0

    def __call__(self, event: Event) -> None:
        if not isinstance(event, ImageRegistered):
            return
        if event.estimator == "initial-pair":
            self._pair_images += 1
            if self._pair_images % 2 == 0 and self.initial_pair is not None:
                self.initial_pair()
        elif self.next_image is not None:
            self.next_image()


def incremental_mapping(
    database_path: str | Path,
    image_path: str | Path,
    output_path: str | Path,
    options: Options = None,
    input_path: str | Path | None = "",
    initial_image_pair_callback: Callable[[], None] | None = None,
    next_image_callback: Callable[[], None] | None = None,
    *,
    config: MapperConfig | None = None,
) -> dict[int, pycolmap.Reconstruction]:
    """``pycolmap.incremental_mapping`` with our mapper: P3.5P registers every untrusted focal.

    Args:
        database_path: a COLMAP database with keypoints and two-view geometries (any tool's:
            descriptors are not needed).
        image_path: the images, read only for point colours (``extract_colors``).
        output_path: created if missing; model ``k`` is written to ``output_path/<k>/`` (the
            five binary files pycolmap writes), all models renamed into place together.
        options: ``IncrementalPipelineOptions`` or its dict form (see
            :func:`mapper_config_from_options`); None: our defaults.
        input_path: a model of this database to continue (its image ids and names must be the
            database's); it is never modified. ``""`` or None: map from scratch.
        initial_image_pair_callback: called with no arguments after each initial pair.
        next_image_callback: called with no arguments after each further registered image.
        config: our settings for everything ``options`` leaves at pycolmap's default.

    Returns:
        The models by index, the continued one (if any) first, as ``output_path/<k>/`` holds them.

    Raises:
        PipelineError: a missing database or image folder, an unreadable input model, an
            output that would overwrite the input, or a database that cannot be mapped.
        ValueError: options that are unknown, refused or invalid (the field is named).
    """
    run = mapper_config_from_options(options, config)
    database_path, image_path, output_path = Path(database_path), Path(image_path), Path(output_path)
    if not database_path.is_file():
        raise PipelineError(f"database not found: {database_path}")
    if not image_path.is_dir():
        raise PipelineError(f"image folder not found: {image_path}")
    existing = None
    if input_path:
        input_path = Path(input_path)
        _check_output_spares_input(output_path, input_path)
        existing = load_model(input_path)
    elif run.fix_existing_frames:
        logger.info("fix_existing_frames without input_path: no existing frames to fix")
    observers = [_Callbacks(initial_image_pair_callback, next_image_callback)]
    models = run_mapper(
        database_path,
        image_path,
        run.config,
        observers,
        image_names=run.image_names or None,
        existing_model=existing,
        fix_existing_frames=run.fix_existing_frames,
        constant_camera_ids=run.constant_camera_ids,
    )
    write_models(models, output_path)
    return dict(enumerate(models))


def _check_output_spares_input(output_path: Path, input_path: Path) -> None:
    """The input model is never written to: not as ``output_path/<k>``, nor by a folder in it."""
    output, model = output_path.resolve(), input_path.resolve()
    if output == model or model in output.parents or (model.parent == output and model.name.isdigit()):
        raise PipelineError(f"the output {output_path} would write into the input model {input_path}")


def write_models(models: list[pycolmap.Reconstruction], output_path: Path) -> list[Path]:
    """Write ``models`` to ``output_path/<k>/`` as pycolmap does, all renamed into place together.

    Folders of earlier runs beyond ``len(models)`` are left, as pycolmap leaves them.
    """
    output_path = Path(output_path)
    targets = [output_path / str(k) for k in range(len(models))]
    output_path.mkdir(parents=True, exist_ok=True)
    with atomic_outputs() as outputs:
        for model, target in zip(models, targets):
            tmp = outputs.path(target, directory=True)
            tmp.mkdir(parents=True, exist_ok=True)
            model.write(str(tmp))
    return targets


#: ``colmap mapper`` flags whose name is not the option field's (COLMAP's option manager).
_COLMAP_FLAG_ALIASES = {"local_ba_min_tri_angle": "mapper.ba_local_min_tri_angle"}


def options_from_colmap_flags(flags: Mapping[str, str]) -> dict[str, Any]:
    """``IncrementalPipelineOptions`` in dict form from ``colmap mapper``'s ``--Mapper.KEY VALUE``
    flags (``flags``: KEY → VALUE text), spelled as COLMAP spells them: a top-level field, a field
    of ``mapper``, or ``tri_`` + a field of ``triangulation``.

    Raises:
        ValueError: a key no field answers to, or a value that is not of the field's type.
    """
    defaults = flatten_options(pycolmap.IncrementalPipelineOptions().todict())
    options: dict[str, Any] = {}
    for key, text in flags.items():
        field = _COLMAP_FLAG_ALIASES.get(key)
        if field is None:
            candidates = [key, f"mapper.{key}"] + ([f"triangulation.{key[4:]}"] if key.startswith("tri_") else [])
            field = next((name for name in candidates if name in defaults), None)
        if field is None:
            raise ValueError(f"unknown option --Mapper.{key}")
        node = options
        *parents, leaf = field.split(".")
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = _parse_flag(key, text, defaults[field])
    return options


def _parse_flag(key: str, text: str, default: Any) -> Any:
    """``text`` as a value of ``default``'s type (booleans as COLMAP writes them: 1/0, true/false)."""
    try:
        if isinstance(default, bool):
            lowered = text.strip().lower()
            if lowered not in ("1", "0", "true", "false"):
                raise ValueError(text)
            return lowered in ("1", "true")
        if isinstance(default, (set, list)):
            return {int(item) for item in text.split(",") if item.strip()}
        if isinstance(default, (int, float, str, Path)):
            return type(default)(text)
    except ValueError:
        raise ValueError(f"--Mapper.{key}: cannot read {text!r} as a {type(default).__name__}") from None
    raise ValueError(f"--Mapper.{key}: options of type {type(default).__name__} cannot be set from the command line")


def fields_table() -> str:
    """The Markdown table of :data:`FIELDS` that docs/pycolmap-and-hloc.md holds (tested)."""
    defaults = flatten_options(pycolmap.IncrementalPipelineOptions().todict())
    ours = MapperConfig()

    def text(value: Any) -> str:
        return {True: "true", False: "false"}[value] if isinstance(value, bool) else str(value)

    rows = ["| field | pycolmap's default | here | ours while left at pycolmap's default |", "|---|---|---|---|"]
    for key, (kind, target) in FIELDS.items():
        ours_default = "—"
        if kind == "config":
            name = target[0] if isinstance(target, tuple) else target
            what, ours_default = f"honoured: `mapper.{name}`", text(getattr(ours, name))
        elif kind == "run":
            what = f"honoured: {target}"
        elif kind == "copy":
            what = f"pycolmap overwrites it from `{target}`: must agree with it"
        else:
            what = f"**refused** when set: {target}"
        rows.append(f"| `{key}` | {text(defaults[key])} | {what} | {ours_default} |")
    return "\n".join(rows) + "\n"
