"""Strict typed configs: nested frozen dataclasses built from dicts, YAML files and CLI overrides.

Every component defines its own frozen dataclass of settings (``PanoramaConfig``, ``PPOConfig``,
...); the top-level config nests them as fields.  This module turns plain data into those
dataclasses and back, checking every key and value against the fields' annotations:

* ``from_dict(PPOConfig, {"lr": 3e-4})``: unknown keys, wrong types and values rejected by a
  dataclass's ``__post_init__`` (a ``ValueError``) raise `ConfigError` naming the dotted key;
  missing keys take the field defaults.
* ``apply_overrides(cfg, ["ppo.lr=3e-4", "agent.variant=vgm"])``: dotted ``key=value`` overrides,
  values read by YAML 1.2 core-schema scalar rules (``3e-4`` is a float, ``yes`` is a string, only
  ``true``/``false`` are booleans, ``null`` or ``~`` is None).  For a field that takes a string,
  a value that YAML reads as something else (``run.name=2024``) is kept as the raw text.
* ``load_yaml(cls, path, overrides)`` / ``save_yaml(cfg, path)``: a YAML file may start from
  another with a top-level ``base: other.yaml`` (relative to the file; nested sections merge,
  other values replace).  The top-level key ``base`` is therefore reserved in files.

* ``build(cls, data, overrides)``: the config from plain data (a file's merged mapping) and
  overrides laid on it as data, then built once, so presets see every explicit key.
* Presets: a dataclass may define a classmethod ``config_preset(given, base) -> mapping`` giving
  values for the keys *not* in ``given`` (e.g. the named agent variant's settings).  The order is
  field defaults (or ``base``) -> preset -> explicit keys.

Float values must be finite: NaN and ±inf are refused for every float key, from files and
overrides alike.  ``check_choices(obj, section)`` re-checks a dataclass's ``Literal`` fields for
objects built directly in Python.

Supported annotations: ``int``, ``float`` (ints accepted), ``bool`` (only real booleans), ``str``,
``Literal[...]``, ``tuple[T, ...]``, ``tuple[A, B]``, ``list[T]``, ``dict[K, V]``, ``Optional[T]``
/ ``T | None``, other unions, ``Any`` and nested dataclasses.  Annotations are resolved with
`typing.get_type_hints`, so config classes must live at module level.

Errors are `ConfigError` (a ``ValueError``) with one-line messages for a CLI; every CLI exits
through `memonav_jax.cli.error_exit` (``error: <message>`` on stderr, status 2).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin

import numpy as np
import yaml

BASE_KEY = "base"
_MISSING = object()
_MAX_SHOWN_CHARS = 60


class ConfigError(ValueError):
    """A config problem, worded as one line for a CLI (``error: <message>``)."""

    def __init__(self, message: str):
        super().__init__(str(message).replace("\n", " "))


# ----------------------------------------------------------------------------- YAML 1.2 scalars

_NULL_RE = r"^(?:~|null|Null|NULL|)$"
_BOOL_RE = r"^(?:true|True|TRUE|false|False|FALSE)$"
_INT_RE = r"^(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)$"
_FLOAT_RE = (r"^(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
             r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))$")


def _construct_int(loader, node) -> int:
    text = loader.construct_scalar(node)
    if text.startswith("0o"):
        return int(text[2:], 8)
    if text.startswith("0x"):
        return int(text[2:], 16)
    return int(text)


def _construct_float(loader, node) -> float:
    text = loader.construct_scalar(node).lower()
    if text.endswith(".inf"):
        return float("-inf") if text.startswith("-") else float("inf")
    return float("nan") if text == ".nan" else float(text)


def _add_core_schema(cls, replace: bool) -> None:
    """Adds the YAML 1.2 core-schema implicit scalar types to a PyYAML Loader or Dumper class."""
    if replace:
        cls.yaml_implicit_resolvers = {}
        cls.add_implicit_resolver("tag:yaml.org,2002:merge", re.compile(r"^(?:<<)$"), ["<"])
    cls.add_implicit_resolver("tag:yaml.org,2002:null", re.compile(_NULL_RE), None)
    cls.add_implicit_resolver("tag:yaml.org,2002:bool", re.compile(_BOOL_RE), None)
    cls.add_implicit_resolver("tag:yaml.org,2002:int", re.compile(_INT_RE), None)
    cls.add_implicit_resolver("tag:yaml.org,2002:float", re.compile(_FLOAT_RE), None)


class _Loader(yaml.SafeLoader):
    """SafeLoader reading plain scalars by the YAML 1.2 core schema."""


class _Dumper(yaml.SafeDumper):
    """SafeDumper quoting every string that YAML 1.1 or 1.2 would read as another type."""


_add_core_schema(_Loader, replace=True)
_add_core_schema(_Dumper, replace=False)
_Loader.add_constructor("tag:yaml.org,2002:int", _construct_int)
_Loader.add_constructor("tag:yaml.org,2002:float", _construct_float)


# ----------------------------------------------------------------------------- messages


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else str(name)


def _show(value: Any) -> str:
    text = repr(value)
    if len(text) > _MAX_SHOWN_CHARS:
        text = text[: _MAX_SHOWN_CHARS - 3] + "..."
    return f"{text} ({type(value).__name__})"


def _type_name(annotation: Any) -> str:
    """A short human name for an annotation: ``float or null``, ``list of int``, ..."""
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _type_name(a) for a in args)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (tuple, list):
        if (len(args) == 2 and args[1] is Ellipsis) or (origin is list and args):
            return f"list of {_type_name(args[0])}"
        if args:
            return f"list of {len(args)} items ({', '.join(_type_name(a) for a in args)})"
        return "list"
    if origin is dict or annotation is dict:
        return "mapping"
    if _is_dataclass_type(annotation):
        return f"mapping ({annotation.__name__} section)"
    return getattr(annotation, "__name__", repr(annotation))


def _type_error(key: str, annotation: Any, value: Any) -> ConfigError:
    return ConfigError(f"'{key}' expects {_type_name(annotation)}, got {_show(value)}")


def _unknown_key_error(path: str, name: Any, valid: Sequence[str]) -> ConfigError:
    message = f"unknown key '{_join(path, name)}'"
    close = difflib.get_close_matches(str(name), list(valid), n=1, cutoff=0.5)
    if close:
        return ConfigError(f"{message}; did you mean '{_join(path, close[0])}'?")
    where = f"under '{path}'" if path else "at the top level"
    return ConfigError(f"{message}; valid keys {where}: {', '.join(valid) or '(none)'}")


# ----------------------------------------------------------------------------- dataclass fields


def _is_dataclass_type(annotation: Any) -> bool:
    return isinstance(annotation, type) and dataclasses.is_dataclass(annotation)


def _require_dataclass_type(cls: Any) -> None:
    if not _is_dataclass_type(cls):
        raise ConfigError(f"expected a dataclass type such as PPOConfig, got {_show(cls)}")


def _require_dataclass_instance(cfg: Any) -> None:
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise ConfigError(f"expected a config dataclass instance, got {_show(cfg)}")


@functools.lru_cache(maxsize=None)
def _field_types(cls: type) -> dict[str, Any]:
    """{field name: resolved annotation} of the fields set through ``__init__``."""
    try:
        hints = typing.get_type_hints(cls)
    except (NameError, TypeError) as exc:
        raise ConfigError(f"cannot resolve the annotations of {cls.__name__}: {exc}") from None
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if f.init}


def _default_of(cls: type, name: str, base: Any) -> Any:
    """The value a missing key takes: from ``base`` if given, else the field default."""
    if base is not None:
        return getattr(base, name)
    field = next(f for f in dataclasses.fields(cls) if f.name == name)
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return _MISSING


def _instantiate(cls: type, values: dict, path: str) -> Any:
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        where = f"'{path}'" if path else cls.__name__
        raise ConfigError(f"invalid {where}: {exc}") from None


def _build(cls: type, data: Any, path: str, base: Any = None) -> Any:
    """``cls`` from a mapping; missing keys come from ``base`` (an instance) or the defaults."""
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise _type_error(path or cls.__name__, cls, data)
    annotations = _field_types(cls)
    for name in data:
        if name not in annotations:
            raise _unknown_key_error(path, name, list(annotations))
    preset = _preset_of(cls, data, base)
    values = {}
    for name, annotation in annotations.items():
        key, default = _join(path, name), _default_of(cls, name, base)
        if name in data:
            values[name] = _coerce(data[name], annotation, key, default)
        elif name in preset:
            values[name] = _coerce(preset[name], annotation, key, default)
        elif default is _MISSING:
            raise ConfigError(f"missing required key '{key}'")
        else:
            values[name] = default
    return _instantiate(cls, values, path)


def _preset_of(cls: type, data: Mapping, base: Any) -> Mapping:
    """The values ``cls.config_preset`` gives the keys missing from ``data`` ({} without a hook)."""
    hook = getattr(cls, "config_preset", None)
    return dict(hook(data, base)) if hook is not None else {}


def check_choices(obj: Any, section: str) -> None:
    """Raises ValueError naming ``section.field`` and the valid choices for a ``Literal`` field
    of the dataclass ``obj`` that holds another value (for configs built directly in Python)."""
    for name, annotation in _field_types(type(obj)).items():
        if get_origin(annotation) is Literal and not _is_option(getattr(obj, name), get_args(annotation)):
            raise ValueError(f"{section}.{name} must be {_type_name(annotation)}, "
                             f"got {_show(getattr(obj, name))}")


def _is_option(value: Any, options: tuple) -> bool:
    return any(value == option and type(value) is type(option) for option in options)


# ----------------------------------------------------------------------------- value checks


def _coerce(value: Any, annotation: Any, key: str, default: Any = _MISSING) -> Any:
    """``value`` checked against ``annotation`` (ints widened to float, lists to tuples)."""
    origin = get_origin(annotation)
    if annotation is Any:
        return value
    if origin in (Union, types.UnionType):
        return _coerce_union(value, annotation, key, default)
    if origin is Literal:
        return _coerce_literal(value, annotation, key)
    if origin in (tuple, list) or annotation in (tuple, list):
        return _coerce_sequence(value, annotation, key)
    if origin is dict or annotation is dict:
        return _coerce_mapping(value, annotation, key)
    if _is_dataclass_type(annotation):
        base = default if isinstance(default, annotation) else None
        return _build(annotation, value, key, base)
    if annotation in (bool, int, float, str):
        return _coerce_scalar(value, annotation, key)
    raise ConfigError(f"'{key}' has an annotation configlib cannot check ({annotation!r}); use int, "
                      "float, bool, str, Literal, tuple, list, dict, Optional or a dataclass")


def _coerce_scalar(value: Any, annotation: type, key: str) -> Any:
    is_bool = isinstance(value, (bool, np.bool_))
    if annotation is bool and is_bool:
        return bool(value)
    if annotation is int and isinstance(value, (int, np.integer)) and not is_bool:
        return int(value)
    if annotation is float and isinstance(value, (int, float, np.integer, np.floating)) and not is_bool:
        if not math.isfinite(value):
            raise ConfigError(f"'{key}' must be a finite number, got {float(value)!r}")
        return float(value)
    if annotation is str and isinstance(value, str):
        return value
    raise _type_error(key, annotation, value)


def _coerce_union(value: Any, annotation: Any, key: str, default: Any) -> Any:
    arms = [a for a in get_args(annotation) if a is not type(None)]
    if value is None:
        if len(arms) < len(get_args(annotation)):
            return None
        raise _type_error(key, annotation, value)
    if float in arms and isinstance(value, (float, np.floating)) and not math.isfinite(value):
        return _coerce_scalar(value, float, key)  # names the non-finite value
    if len(arms) == 1 and arms[0] not in (bool, int, float, str):
        return _coerce(value, arms[0], key, default)  # keeps the section's or item's own message
    for arm in arms:
        try:
            return _coerce(value, arm, key, default)
        except ConfigError:
            continue
    raise _type_error(key, annotation, value)


def _coerce_literal(value: Any, annotation: Any, key: str) -> Any:
    options = get_args(annotation)
    if _is_option(value, options):
        return value
    message = f"'{key}' must be {_type_name(annotation)}, got {_show(value)}"
    close = difflib.get_close_matches(str(value), [str(o) for o in options], n=1, cutoff=0.5)
    raise ConfigError(f"{message}; did you mean {close[0]!r}?" if close else message)


def _coerce_sequence(value: Any, annotation: Any, key: str) -> Any:
    origin = get_origin(annotation) or annotation
    if not isinstance(value, (list, tuple)):
        raise _type_error(key, annotation, value)
    args = get_args(annotation)
    if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
        if len(value) != len(args):
            raise ConfigError(f"'{key}' expects {_type_name(annotation)}, got {len(value)} items: "
                              f"{_show(value)}")
        items = [_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
    elif args:
        items = [_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value)]
    else:
        items = list(value)
    return tuple(items) if origin is tuple else items


def _coerce_mapping(value: Any, annotation: Any, key: str) -> dict:
    if not isinstance(value, Mapping):
        raise _type_error(key, annotation, value)
    key_type, value_type = get_args(annotation) or (Any, Any)
    return {_coerce(k, key_type, _join(key, k)): _coerce(v, value_type, _join(key, k))
            for k, v in value.items()}


# ----------------------------------------------------------------------------- public API


def from_dict(cls: type, data: Mapping, path: str = "") -> Any:
    """Builds the dataclass ``cls`` (nested sections included) from a plain mapping.

    Args:
      cls: a dataclass type; nested dataclass fields are built from nested mappings.
      data: {key: value}; missing keys take the fields' defaults.
      path: the dotted prefix of ``data`` inside a larger config, used in error messages.
    Raises:
      ConfigError: on an unknown key (with the closest valid key), a value of the wrong type,
        a missing required key, or a ``ValueError`` from a dataclass's ``__post_init__``.
    """
    _require_dataclass_type(cls)
    return _build(cls, data, path)


def changed_keys(old: dict, new: dict, prefix: str = "") -> set[str]:
    """Dotted keys whose values differ between two nested config dicts."""
    keys = set()
    for name in set(old) | set(new):
        a, b, key = old.get(name), new.get(name), f"{prefix}{name}"
        if isinstance(a, dict) and isinstance(b, dict):
            keys |= changed_keys(a, b, f"{key}.")
        elif a != b:
            keys.add(key)
    return keys


def to_dict(cfg: Any) -> dict:
    """The config as plain YAML-ready data: nested dicts, lists for tuples, Python scalars."""
    _require_dataclass_instance(cfg)
    return {f.name: _plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg) if f.init}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return to_dict(value)
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, np.generic):
        return value.item()
    return value


def apply_overrides(cfg: Any, overrides: Sequence[str]) -> Any:
    """A copy of ``cfg`` with dotted ``key=value`` overrides applied, later ones winning.

    Values are read as YAML 1.2 scalars or flow collections (``[1, 2]``, ``{lr: 1e-3}``); a
    section may be replaced whole (``ppo={lr: 1e-3}``: its other keys keep the current values).
    Raises ConfigError as `from_dict` does, and on an item without ``=``.
    """
    _require_dataclass_instance(cfg)
    return _build(type(cfg), overrides_as_data(type(cfg), overrides), "", base=cfg)


def overrides_as_data(cls: type, overrides: Sequence[str]) -> dict:
    """Dotted ``key=value`` overrides as a nested mapping of values read for ``cls``'s fields."""
    if isinstance(overrides, str):
        raise ConfigError(f"overrides must be a list of 'key=value' strings, got the single string "
                          f"{overrides!r}; wrap it in a list")
    nested: dict = {}
    for item in overrides:
        key, raw = _split_override(item)
        annotation = _annotation_at(cls, key)
        _set_nested(nested, key, _parse_override_value(raw, annotation, key))
    return nested


def build(cls: type, data: Mapping, overrides: Sequence[str] = ()) -> Any:
    """``cls`` from ``data`` with the overrides merged into it as data, built once.

    Every key given in ``data`` or an override counts as explicit (a preset fills only the rest).
    Raises ConfigError as `from_dict` and `apply_overrides` do.
    """
    _require_dataclass_type(cls)
    return _build(cls, _deep_merge(dict(data), overrides_as_data(cls, overrides)), "")


def _split_override(item: Any) -> tuple[str, str]:
    if not isinstance(item, str) or "=" not in item:
        raise ConfigError(f"override {item!r} must look like key=value, e.g. ppo.lr=3e-4")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {item!r} has a malformed key; use dotted names like ppo.lr")
    return key, raw.strip()


def _annotation_at(cls: type, dotted: str) -> Any:
    """The annotation of the field a dotted key names; unknown keys raise ConfigError."""
    annotation, path = cls, ""
    for name in dotted.split("."):
        section = _section_type(annotation)
        if section is dict:
            annotation, path = (get_args(annotation) or (Any, Any))[1], _join(path, name)
            continue
        if section is None:
            raise ConfigError(f"'{path}' is a {_type_name(annotation)} value, not a section; "
                              f"cannot set '{dotted}'")
        fields = _field_types(section)
        if name not in fields:
            raise _unknown_key_error(path, name, list(fields))
        annotation, path = fields[name], _join(path, name)
    return annotation


def _section_type(annotation: Any) -> Any:
    """The dataclass a key can descend into (through Optional), ``dict`` for mappings, or None."""
    if get_origin(annotation) in (Union, types.UnionType):
        arms = [a for a in get_args(annotation) if a is not type(None)]
        return _section_type(arms[0]) if len(arms) == 1 else None
    if _is_dataclass_type(annotation):
        return annotation
    if get_origin(annotation) is dict or annotation is dict:
        return dict
    return None


def _parse_override_value(raw: str, annotation: Any, key: str) -> Any:
    try:
        parsed = yaml.load(raw, Loader=_Loader)
    except yaml.YAMLError:
        parsed = _MISSING
    if parsed is not _MISSING and _fits(parsed, annotation, key):
        return parsed
    if _fits(raw, annotation, key):
        return raw
    if parsed is _MISSING:
        raise ConfigError(f"cannot read the value of override '{key}={raw}' as YAML")
    return parsed


def _fits(value: Any, annotation: Any, key: str) -> bool:
    try:
        _coerce(value, annotation, key)
    except ConfigError:
        return False
    return True


def _set_nested(nested: dict, dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = nested
    for depth, name in enumerate(parents):
        child = node.setdefault(name, {})
        if not isinstance(child, dict):
            prefix = ".".join(parents[: depth + 1])
            raise ConfigError(f"override of '{dotted}' conflicts with an earlier override that set "
                              f"'{prefix}' to {_show(child)}")
        node = child
    if isinstance(value, dict) and isinstance(node.get(leaf), dict):
        node[leaf] = _deep_merge(node[leaf], value)
    else:
        node[leaf] = value


def _deep_merge(base: dict, over: Mapping) -> dict:
    """``base`` with ``over`` laid on top: nested mappings merge, everything else replaces."""
    merged = dict(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = _deep_merge(dict(merged[key]), value)
        else:
            merged[key] = value
    return merged


def save_yaml(cfg: Any, path: str | Path) -> Path:
    """Writes ``to_dict(cfg)`` as YAML (parent folders created); returns the path."""
    path = Path(path)
    text = yaml.dump(to_dict(cfg), Dumper=_Dumper, sort_keys=False, default_flow_style=False)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as exc:
        raise ConfigError(f"cannot write config file {path}: {exc.strerror}") from None
    return path


def load_yaml(cls: type, path: str | Path, overrides: Sequence[str] = ()) -> Any:
    """Reads a YAML config (following its ``base:`` chain), builds ``cls``, applies overrides.

    Raises:
      ConfigError: the file (or a base) is missing or not valid YAML, the ``base`` chain loops,
        or any key or value is wrong (the message starts with the file path).
    """
    _require_dataclass_type(cls)
    path = Path(path)
    data = _read_with_bases(path, ())
    try:
        cfg = _build(cls, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return build(cls, data, overrides) if overrides else cfg


def _read_with_bases(path: Path, seen: tuple[Path, ...]) -> dict:
    resolved = path.resolve()
    if resolved in seen:
        raise ConfigError(f"{path}: the '{BASE_KEY}' chain loops back to this file")
    data = _read_mapping(path)
    base = data.pop(BASE_KEY, None)
    if base is None:
        return data
    if not isinstance(base, str) or not base.strip():
        raise ConfigError(f"{path}: '{BASE_KEY}' must be a YAML file name relative to "
                          f"{path.parent}, got {_show(base)}")
    return _deep_merge(_read_with_bases(path.parent / base, seen + (resolved,)), data)


def _read_mapping(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.load(path.read_text(), Loader=_Loader)
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: invalid YAML{_yaml_location(exc)}: "
                          f"{getattr(exc, 'problem', None) or exc}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of keys to values, "
                          f"got {type(data).__name__}")
    return data


def _yaml_location(exc: yaml.YAMLError) -> str:
    mark = getattr(exc, "problem_mark", None)
    return f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
