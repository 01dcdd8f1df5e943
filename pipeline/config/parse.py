"""Checking plain data (params.yaml's, or built from command-line options) against the sections.

One walk over the annotations of `pipeline.config.sections` does it all: types, `Literal`
choices, tagged unions (`kind`), `range` and `names` metadata, required keys and unknown ones,
each error a `ConfigError` naming the key's dotted path. `load_params` validates the whole file
up front, so a misspelt key, a wrong type or a missing required key fails before any stage
does work.
An experiment is the one nested exception: params.yaml splits it into `train` and `eval`
dicts for DVC (see `pipeline.config.experiments`), which are merged into its flat dataclass.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import stat
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, TypeVar, Union

from pipeline.config.experiments import (
    HOME,
    SECTIONS,
    ExperimentConfig,
    check_experiment,
    experiment_key,
    section_keys,
)
from pipeline.config.sections import BagSourceConfig, Params, SourceConfig
from pipeline.config.yaml_file import load_yaml
from pipeline.errors import ConfigError, os_error_message
from pipeline.prompt import Prompt

T = TypeVar("T")
NAME_RE = re.compile(r"[a-z0-9][a-z0-9_-]*")


def _cut(text: str, width: int = 60) -> str:
    return text if len(text) <= width else text[: width - 3] + "..."


def short(value: Any) -> str:
    """A value quoted in a message, cut short (a value can be pages long)."""
    return _cut(repr(value))


def check_name(name: str, what: str) -> str:
    """Names become paths (data/imported/<name>.zarr): keep them to a safe alphabet."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise ConfigError(
            f"{what} name {short(name)} is not allowed: use lower-case letters, digits, '_' "
            "and '-', starting with a letter or digit"
        )
    return name


def check_prompt(prompt: Any, where: str) -> str:
    """A prompt as params.yaml holds it (a string), checked by the one rule (`Prompt.parse`)."""
    if not isinstance(prompt, str):
        raise ConfigError(f"{where} is {short(prompt)}; it must name a class, e.g. 'rice. bowl.'")
    Prompt.parse(prompt, where)
    return prompt


def declared_cameras(source: SourceConfig) -> list[str] | None:
    """The cameras a source's import holds as its section says: a bag folder's `image_key`, an
    HDF5 file's `cameras`; None when the section leaves them to the file (every camera)."""
    if isinstance(source, BagSourceConfig):
        return [source.image_key]
    return source.cameras


def check_cameras(cameras: list[str], have: list[str], where: str, source: str) -> None:
    """Cameras a variant asks for must be cameras of its source."""
    for cam in cameras:
        if cam not in have:
            raise ConfigError(
                f"{where} names {short(cam)}, which is not a camera of source {source} "
                f"(its cameras: {', '.join(have) or 'none'})"
            )


_SINGULAR = {
    "sources": "source",
    "variants": "variant",
    "experiments": "experiment",
    "exports": "export",
}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Check `value` against the annotation `tp` and build dataclasses; raise naming `where`."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        kinds = [a for a in options if dataclasses.is_dataclass(a) and "kind" in _hints(a)]
        if kinds:
            return _convert_tagged(kinds, value, where)
        errors = []
        for option in options:
            try:
                return _convert(option, value, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0])
    if origin is Literal:
        if value not in args:
            allowed = ", ".join(repr(a) for a in args)
            raise ConfigError(f"{where} is {short(value)}; allowed: {allowed}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be a list, got {short(value)}")
        return [_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a mapping, got {short(value)}")
        return {
            check_name(k, _SINGULAR.get(where, where)): _convert(args[1], v, f"{where}.{k}")
            for k, v in value.items()
        }
    if tp is ExperimentConfig:
        return _build_experiment(value, where)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {short(value)}")
        return float(value)
    if tp is int or tp is bool or tp is str:
        if type(value) is not tp:
            raise ConfigError(f"{where} must be {_type_name(tp)}, got {short(value)}")
        return value
    raise TypeError(f"unsupported annotation {tp!r} at {where}")  # a bug here, not user input


def _hints(cls: Any) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _convert_tagged(options: list[Any], value: Any, where: str) -> Any:
    if not isinstance(value, dict) or "kind" not in value:
        raise ConfigError(f"{where} needs a 'kind' key")
    for option in options:
        if value["kind"] in typing.get_args(_hints(option)["kind"]):
            return _build(option, value, where)
    allowed = ", ".join(repr(typing.get_args(_hints(o)["kind"])[0]) for o in options)
    raise ConfigError(f"{where}.kind is {short(value['kind'])}; allowed: {allowed}")


Label = Callable[[str], str]


def _mapping(value: Any, where: str) -> dict[Any, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a mapping, got {short(value)}")
    return value


def _build(cls: Any, value: Any, where: str, label: Label | None = None) -> Any:
    """`cls` from mapping `value`; `label` names a key in messages (default: `where.key`)."""
    value = _mapping(value, where)
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(_cut(str(k)) for k in set(value) - set(fields))
    if unknown:
        known = ", ".join(fields)
        raise ConfigError(
            f"unknown key {where + '.' if where else ''}{unknown[0]} (known keys: {known})"
        )
    kwargs = {}
    for name, f in fields.items():
        path = label(name) if label else f"{where}.{name}" if where else name
        if name in value:
            kwargs[name] = _convert(hints[name], value[name], path)
            _check_range(f, kwargs[name], path)
            _check_names(f, kwargs[name], path)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"missing required key {path}")
    return cls(**kwargs)


_READERS = {"train": " (train@ reads it)", "eval": " (only evaluate@ reads it)", None: ""}


def _misplaced(where: str, section: str | None, key: Any) -> ConfigError:
    """A key found in `section` (None: the experiment's top level) that is not one of its."""
    at = f"{where}.{section}" if section else where
    if key not in HOME:
        here = section_keys(section) if section else [*section_keys(None), *SECTIONS.values()]
        return ConfigError(f"unknown key {at}.{_cut(str(key))} (known keys: {', '.join(here)})")
    home = HOME[key]
    right = f"{where}.{home}" if home else where
    return ConfigError(f"{at}.{key} is in the wrong place: it belongs in {right}{_READERS[home]}")


def _build_experiment(value: Any, where: str) -> ExperimentConfig:
    """`experiments.<name>`: `variant` (and `device`) beside the `train` and `eval` dicts,
    merged into the flat dataclass; each key is checked to be in its own dict."""
    value = _mapping(value, where)
    top = section_keys(None)
    for key in sorted(value, key=str):
        if key not in top and key not in SECTIONS.values():
            raise _misplaced(where, None, key)
    flat = {k: value[k] for k in top if k in value}
    for section in SECTIONS.values():
        if section not in value:
            raise ConfigError(
                f"missing required key {where}.{section}; write `{section}: {{}}` if it sets "
                "nothing (dvc.yaml lists it, and DVC refuses a listed key that is missing)"
            )
        sub = _mapping(value[section], f"{where}.{section}")
        for key in sorted(sub, key=str):
            if key not in section_keys(section):
                raise _misplaced(where, section, key)
        flat |= sub
    exp: ExperimentConfig = _build(
        ExperimentConfig, flat, where, lambda name: f"{where}.{experiment_key(name)}"
    )
    return exp


def _check_range(f: dataclasses.Field[Any], value: Any, path: str) -> None:
    """Bounds declared as field metadata `range: (low, high)`, either end None for open; for a
    list, `range` bounds each value and `length: (low, high)` how many there are."""
    low, high = f.metadata.get("range", (None, None))
    if value is None:
        return
    if isinstance(value, list):
        shortest, longest = f.metadata.get("length", (None, None))
        if (shortest is not None and len(value) < shortest) or (
            longest is not None and len(value) > longest
        ):
            span = f"at least {shortest}" if longest is None else f"{shortest} to {longest}"
            raise ConfigError(f"{path} has {len(value)} values; it takes {span}")
        numbers = [v for v in value if isinstance(v, int | float) and not isinstance(v, bool)]
        if any((low is not None and v < low) or (high is not None and v > high) for v in numbers):
            span = f"at least {low}" if high is None else f"between {low} and {high}"
            raise ConfigError(f"{path} is {short(value)}; each value must be {span}")
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{path} is {value!r}; it must be a finite number")
    if (low is not None and value < low) or (high is not None and value > high):
        span = f"at least {low}" if high is None else f"between {low} and {high}"
        raise ConfigError(f"{path} is {short(value)}; it must be {span}")


def _check_names(f: dataclasses.Field[Any], value: Any, path: str) -> None:
    """A list declared with field metadata `names: True` names things by position (joints):
    at least one, none empty, none twice."""
    if not f.metadata.get("names") or value is None:
        return
    if not value:
        raise ConfigError(f"{path} is an empty list; name at least one, or leave it out")
    if blank := [i for i, v in enumerate(value) if not v.strip()]:
        raise ConfigError(f"{path} holds an empty name (item {blank[0] + 1} of {len(value)})")
    if len(set(value)) != len(value):
        twice = next(v for v in value if value.count(v) > 1)
        raise ConfigError(f"{path} names {short(twice)} twice")


def flag(name: str) -> str:
    """How a config key is spelt on the command line: `box_threshold` -> `--box-threshold`."""
    return "--" + name.replace("_", "-")


def parse_section(cls: type[T], data: Any, origin: str, *, label: Label | None = None) -> T:
    """Validate one section (a source, `segment`, ...) given as a mapping, e.g. built from
    command-line options, with the same checks, ranges and defaults as params.yaml's.
    `label` names a key in messages (`flag`: as the command-line option that set it).
    An `ExperimentConfig` is given flat here (`{"variant": .., "steps": ..}`), not split."""
    try:
        section: T = _build(cls, data, "", label)
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from None
    return section


def parse_params(data: Any, origin: str = "params.yaml") -> Params:
    """Validate a parsed params mapping and check the cross-references between sections."""
    try:
        params: Params = _build(Params, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{origin}: {exc}") from None
    if params.depth.low >= params.depth.high:
        raise ConfigError(
            f"{origin}: depth.low ({params.depth.low}) must be below "
            f"depth.high ({params.depth.high})"
        )
    for name, variant in params.variants.items():
        if variant.source not in params.sources:
            raise ConfigError(
                f"{origin}: variants.{name}.source is {short(variant.source)}, which is not in "
                f"sources ({', '.join(params.sources) or 'none defined'})"
            )
        check_prompt(variant.prompt, f"{origin}: variants.{name}.prompt")
        have = declared_cameras(params.sources[variant.source])
        if variant.cameras is not None and have is not None:
            where = f"{origin}: variants.{name}.cameras"
            check_cameras(variant.cameras, have, where, variant.source)
    for name, exp in params.experiments.items():
        check_experiment(exp, f"{origin}: experiments.{name}")
        refs = [(exp.variant, "variant"), *((v, experiment_key("eval_on")) for v in exp.eval_on)]
        for ref, key in refs:
            if ref not in params.variants:
                raise ConfigError(
                    f"{origin}: experiments.{name}.{key} names {short(ref)}, which is not in "
                    "variants"
                )
    for name, out in params.exports.items():
        if out.variant not in params.variants:
            raise ConfigError(
                f"{origin}: exports.{name}.variant names {short(out.variant)}, which is not in "
                f"variants ({', '.join(params.variants) or 'none defined'})"
            )
    return params


MAX_BYTES = 8 * 2**20  # params.yaml is a few KB; a file this big is not one, and parsing is slow


def load_params(path: str | Path = "params.yaml") -> Params:
    """Read and validate params.yaml: a regular file (a FIFO or a device would block or never
    end), of a sane size, through a symbolic link if it is one."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ConfigError(
            f"{path}: not found; give an existing params file (./params.yaml: run from the "
            "repository root)"
        ) from None
    except OSError as exc:
        raise ConfigError(f"cannot read the params file: {os_error_message(exc, path)}") from None
    if stat.S_ISDIR(info.st_mode):
        raise ConfigError(f"{path}: is a folder; give the params file, e.g. {path / 'params.yaml'}")
    if not stat.S_ISREG(info.st_mode):
        raise ConfigError(
            f"{path}: is not a regular file (a pipe or a device); give the params file"
        )
    if info.st_size > MAX_BYTES:
        raise ConfigError(
            f"{path}: is {info.st_size / 2**20:.0f} MiB; a params file is a few KB (at most "
            f"{MAX_BYTES // 2**20} MiB): is it the right file?"
        )
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read the params file: {os_error_message(exc, path)}") from None
    return parse_params(load_yaml(path, data), str(path))


def params_or_defaults(path: Path | None) -> Params:
    """What a command with `--params` reads: the file given (which must be a params file: a
    folder or a missing file is refused, never read as the defaults), else ./params.yaml when
    there is one (anything there, a folder or a broken link included), else the defaults."""
    if path is None:
        default = Path("params.yaml")
        return load_params(default) if os.path.lexists(default) else Params()
    return load_params(path)


def to_dict(obj: Any) -> Any:
    """A section as plain JSON-able data, for recording in a store's attributes."""
    return dataclasses.asdict(obj)
