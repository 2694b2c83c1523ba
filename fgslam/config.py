"""Typed configuration: sections are dataclasses with defaults in code.

A run's configuration is one TOML file of sections (``[frontend]``, ``[graph]``,
``[pf]``, ...). :func:`load_sections` fills each section's dataclass from the
file, refusing unknown keys and wrong types with a one-line
:class:`~fgslam.errors.ConfigError`; :func:`sections_to_toml` writes the
effective configuration beside a run's results.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

import tomli_w

from fgslam.errors import ConfigError


def check_ranges(section: str, obj: Any, positive: tuple[str, ...] = (), non_negative: tuple[str, ...] = (),
                 at_least: tuple[tuple[str, int], ...] = ()) -> None:
    """Refuse (``ConfigError``, naming ``[section] key = value``) fields of ``obj`` out of their range.

    ``positive``: > 0; ``non_negative``: >= 0 (NaN fails both); ``at_least``: (name, lowest) pairs.
    A field left at None (unset) is not checked.
    """
    for names, ok, expected in ((positive, lambda v: v > 0, "a positive number"),
                                (non_negative, lambda v: v >= 0, "a number >= 0")):
        for name in names:
            value = getattr(obj, name)
            if value is not None and not ok(value):
                raise ConfigError(f"[{section}] {name} = {value!r}, expected {expected}")
    for name, low in at_least:
        value = getattr(obj, name)
        if value < low:
            raise ConfigError(f"[{section}] {name} = {value!r}, expected at least {low}")


def section_from_dict(cls: type, doc: dict, where: str) -> Any:
    """Build the dataclass ``cls`` from ``doc``; ``where`` names the section in errors."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a table, got {doc!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    values = {}
    for key, value in doc.items():
        if key not in fields:
            raise ConfigError(f"{where}: unknown key '{key}', expected one of {', '.join(fields)}")
        values[key] = _coerce(value, hints[key], f"{where} {key}" if where.endswith("]") else f"{where}: {key}")
    try:
        obj = cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return obj


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        if value not in typing.get_args(hint):
            raise ConfigError(f"{where} = {value!r}, expected one of "
                              + ", ".join(repr(a) for a in typing.get_args(hint)))
        return value
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return _coerce(value, args[0], where)
    if origin in (tuple, list):
        if not isinstance(value, list):
            raise ConfigError(f"{where} = {value!r}, expected an array")
        inner = typing.get_args(hint)[0] if typing.get_args(hint) else Any
        items = [_coerce(v, inner, where) for v in value]
        return tuple(items) if origin is tuple else items
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {value!r}, expected a number")
        if not math.isfinite(value):  # TOML has nan and inf; no setting means either
            raise ConfigError(f"{where} = {value!r}, expected a finite number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r}, expected an integer")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}, expected true or false")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}, expected text")
        return value
    return value


def read_toml(path: str | Path) -> dict:
    """Read a TOML file, mapping every failure to a one-line :class:`ConfigError`."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: not found, expected a TOML configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None


def load_sections(doc: dict, sections: dict[str, type], where: str) -> dict[str, Any]:
    """Fill every section dataclass from the TOML document ``doc`` (defaults where absent)."""
    unknown = [k for k in doc if k not in sections]
    if unknown:
        raise ConfigError(f"{where}: unknown section [{unknown[0]}], expected one of "
                          + ", ".join(f"[{s}]" for s in sections))
    out = {}
    for name, cls in sections.items():
        try:
            out[name] = section_from_dict(cls, doc.get(name, {}), f"{where}: [{name}]")
        except ConfigError as exc:  # a section's own range checks do not know the file: named here
            text = str(exc)
            raise ConfigError(text if text.startswith(f"{where}:") else f"{where}: {text}") from None
    return out


def to_plain(obj: Any) -> Any:
    """A TOML-ready structure from (nested) dataclasses, dropping None values."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if getattr(obj, f.name) is not None}
    if isinstance(obj, dict):
        return {k: to_plain(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if hasattr(obj, "item"):
        return obj.item()
    return obj


def sections_to_toml(sections: dict[str, Any]) -> str:
    """TOML text of the effective configuration.

    TOML has no null: a setting left at None (its default taken from the dataset or
    elsewhere at run time) is listed as a comment at the end of its section, so that
    the file names every setting.
    """
    parts = []
    for name, obj in sections.items():
        text = tomli_w.dumps({name: to_plain(obj)})
        if dataclasses.is_dataclass(obj):
            text += "".join(f"# {f.name} = None (unset: TOML has no null; see the section's docs for what applies)\n"
                            for f in dataclasses.fields(obj) if getattr(obj, f.name) is None)
        parts.append(text)
    return "\n".join(parts)
