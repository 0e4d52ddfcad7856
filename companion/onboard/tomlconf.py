"""TOML tables onto dataclasses, shared by every configuration of the project (service, camera worker): every key
must exist in the dataclass and the value must have the type its annotation says. Standard library and numpy only,
so loading a configuration imports none of the service's adapters."""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any

import numpy as np


class ConfigError(ValueError):
    """A configuration problem, with the offending key in the message."""


def read_toml(path: Path | str) -> dict[str, Any]:
    """The file's top-level table; every way reading it can fail is one :class:`ConfigError` naming the file."""
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: {e}") from None
    except (OSError, UnicodeDecodeError) as e:  # a directory, no permission, not UTF-8
        raise ConfigError(f"cannot read {path}: {e}") from None
    except RecursionError:  # tomllib recurses per nesting level: [[[[... a thousand deep
        raise ConfigError(f"{path}: arrays or tables nested too deeply") from None
    except ValueError as e:  # tomllib's int() of an integer of more than 4300 digits
        raise ConfigError(f"{path}: {e}") from None


def apply_table(obj: Any, table: dict[str, Any], path: str) -> None:
    """Set ``table``'s values onto the dataclass ``obj`` in place (nested tables onto nested dataclasses);
    raises :class:`ConfigError` naming the key (``path`` prefixes it)."""
    hints = typing.get_type_hints(type(obj))
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in table.items():
        name = f"{path}{key}"
        if key not in names:
            raise ConfigError(f"unknown key {name!r}")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{name!r} must be a table")
            apply_table(current, value, name + ".")
            continue
        try:
            setattr(obj, key, _coerce(value, hints[key], current, name))
        except OverflowError:  # TOML integers are unbounded: 1e400 written as digits does not fit a float
            raise ConfigError(f"{name!r} is out of range (an integer beyond the range of a float)") from None


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _coerce(value: Any, hint: Any, current: Any, name: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if isinstance(current, np.ndarray):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{name!r} must be numbers of shape {current.shape}") from None
        if arr.shape != current.shape:
            raise ConfigError(f"{name!r} must have shape {current.shape}")
        return arr
    if origin is tuple:
        if not isinstance(value, list) or len(value) != len(current) or not all(map(_is_number, value)):
            raise ConfigError(f"{name!r} must be a list of {len(current)} numbers")
        return tuple(float(v) for v in value)
    if origin is list:
        if args == (str,):
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f"{name!r} must be a list of strings")
            return list(value)
        if not isinstance(value, list) or not all(map(_is_number, value)):
            raise ConfigError(f"{name!r} must be a list of numbers")
        return [float(v) for v in value]
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name!r} must be true or false")
        return value
    if hint is float:
        if not _is_number(value):
            raise ConfigError(f"{name!r} must be a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name!r} must be an integer")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name!r} must be a string")
        return value
    raise ConfigError(f"{name!r}: unsupported type {hint}")  # a new field with a type this loader lacks
