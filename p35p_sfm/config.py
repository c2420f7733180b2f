"""The one configuration object of a run: a typed dataclass per step, loaded from TOML.

Each field of ``Config`` is a section (``[features]``, ``[matching]``, ...) holding a step's own
dataclass; adding a step's settings means adding one field here and its keys to
``configs/default.toml``. The dataclass defaults are the defaults (``configs/default.toml``
lists the same values, checked by a test). A user file and then ``section.key=value``
overrides are applied on top, and everything is validated before any work starts.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import tomllib

from .errors import ConfigError
from .export import ExportConfig
from .features import FeaturesConfig
from .mapper import MapperConfig
from .matching import MatchingConfig
from .parallel import ParallelConfig
from .register import RegisterConfig
from .viz.options import RerunConfig

__all__ = ["Config", "ConfigError", "load_config", "sections"]


@dataclass(frozen=True)
class Config:
    """Settings of a whole run, one section per pipeline step."""

    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    mapper: MapperConfig = field(default_factory=MapperConfig)
    register: RegisterConfig = field(default_factory=RegisterConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    parallel: ParallelConfig = field(default_factory=ParallelConfig)


def sections() -> dict[str, type]:
    """Section name → the dataclass holding that section's settings."""
    hints = get_type_hints(Config)
    return {f.name: hints[f.name] for f in dataclasses.fields(Config)}


def load_config(path: Path | None = None, overrides: Sequence[str] = ()) -> Config:
    """Defaults, then the TOML file at ``path`` (if any), then ``section.key=value`` overrides.

    Raises ConfigError naming the offending key for an unknown section or key, a value of the
    wrong type or out of range, an unreadable file or a malformed override.
    """
    known = sections()
    values: dict[str, dict[str, Any]] = {name: {} for name in known}
    if path is not None:
        for section, key, value in _read_file(Path(path), known):
            hint = _field_type(known, section, key, str(path))
            values[section][key] = _check(value, hint, f"{section}.{key}")
    for item in overrides:
        dotted, sep, text = item.partition("=")
        section, dot, key = dotted.strip().partition(".")
        if not sep or not dot:
            raise ConfigError(f"override {item!r} is not of the form section.key=value")
        hint = _field_type(known, section, key, f"override {item!r}")
        values[section][key] = _parse(text.strip(), hint, f"{section}.{key}")

    built = {}
    for section, cls in known.items():
        try:
            built[section] = cls(**values[section])
        except ValueError as error:  # range checks in the section's __post_init__
            raise ConfigError(f"invalid [{section}] setting: {error}") from None
    return Config(**built)


def _read_file(path: Path, known: dict[str, type]) -> list[tuple[str, str, Any]]:
    """(section, key, value) for every setting in the TOML file at ``path``."""
    try:
        with path.open("rb") as file:
            data = tomllib.load(file)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"cannot read config file {path}: {error}") from None
    settings = []
    for section, table in data.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: {section!r} is not a [section]; sections: {', '.join(known)}")
        settings.extend((section, key, value) for key, value in table.items())
    return settings


def _field_type(known: dict[str, type], section: str, key: str, where: str) -> Any:
    """The type of setting ``section.key``; ConfigError (with a suggestion) if there is no such setting."""
    if section not in known:
        raise ConfigError(
            f"{where}: unknown section [{section}]{_did_you_mean(section, known)}; sections: {', '.join(known)}"
        )
    hints = get_type_hints(known[section])
    names = [f.name for f in dataclasses.fields(known[section])]
    if key not in names:
        raise ConfigError(
            f"{where}: unknown setting {section}.{key}{_did_you_mean(key, names)}; "
            f"settings in [{section}]: {', '.join(names)}"
        )
    return hints[key]


def _did_you_mean(word: str, choices: Any) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _check(value: Any, hint: Any, key: str) -> Any:
    """``value`` read from TOML, checked against type ``hint`` (ints widen to float, arrays become tuples)."""
    origin, args = get_origin(hint), get_args(hint)
    if origin is Literal:
        if any(value == choice and type(value) is type(choice) for choice in args):
            return value
        raise ConfigError(f"{key} must be one of {', '.join(map(repr, args))}, got {value!r}")
    if origin in (Union, types.UnionType):
        return _first_fitting(value, args, key, _check)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} must be an array, got {value!r}")
        items = _items(value, args, key)
        return tuple(_check(item, item_hint, f"{key}[{i}]") for i, (item, item_hint) in enumerate(items))
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if hint is Path and isinstance(value, str):
        return Path(value)
    if isinstance(hint, type) and isinstance(value, hint) and not (hint is int and isinstance(value, bool)):
        return value
    raise ConfigError(f"{key} must be {_describe(hint)}, got {value!r}")


_TRUE, _FALSE = {"true", "yes", "on", "1"}, {"false", "no", "off", "0"}


def _parse(text: str, hint: Any, key: str) -> Any:
    """The value of type ``hint`` written as ``text`` on the command line."""
    origin, args = get_origin(hint), get_args(hint)
    if origin is Literal:
        for choice in args:
            if str(choice).lower() == text.lower():
                return choice
        raise ConfigError(f"{key} must be one of {', '.join(map(str, args))}, got {text!r}")
    if origin in (Union, types.UnionType):
        return _first_fitting(text, args, key, _parse)
    if origin is tuple:
        parts = [part.strip() for part in text.strip("[]() ").split(",") if part.strip()]
        items = _items(parts, args, key)
        return tuple(_parse(part, item_hint, f"{key}[{i}]") for i, (part, item_hint) in enumerate(items))
    if hint is type(None) and text.lower() in ("none", "null"):
        return None
    if hint is bool and text.lower() in _TRUE | _FALSE:
        return text.lower() in _TRUE
    if hint in (str, Path):
        return hint(text)
    if hint in (int, float):
        try:
            return hint(text)
        except ValueError:
            pass
    raise ConfigError(f"{key} must be {_describe(hint)}, got {text!r}")


def _first_fitting(value: Any, options: tuple[Any, ...], key: str, convert: Any) -> Any:
    """``convert(value, option, key)`` for the first of a union's ``options`` that accepts ``value``."""
    # None first, so that "none" given for an Optional[str] means None rather than the word.
    for option in sorted(options, key=lambda option: option is not type(None)):
        try:
            return convert(value, option, key)
        except ConfigError:
            continue
    raise ConfigError(f"{key} must be {' or '.join(_describe(option) for option in options)}, got {value!r}")


def _items(values: Sequence[Any], args: tuple[Any, ...], key: str) -> list[tuple[Any, Any]]:
    """Pairs (item, item type) of a tuple setting; ConfigError when the length is wrong."""
    if len(args) == 2 and args[1] is Ellipsis:
        return [(value, args[0]) for value in values]
    if len(values) != len(args):
        raise ConfigError(f"{key} must have {len(args)} items, got {len(values)}")
    return list(zip(values, args))


def _describe(hint: Any) -> str:
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string", Path: "a path"}
    if hint is type(None):
        return "none"
    return names.get(hint, getattr(hint, "__name__", str(hint)))
