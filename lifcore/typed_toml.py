"""TOML files into typed frozen dataclasses: the one set of rules of every configuration here.

    raw = read_toml(path, "config file", ConfigError)      # the file as a dict, or ConfigError
    cfg = build(EdgeConfig, raw, ConfigError)               # typed, checked; errors name the dotted key
    cfg = load_typed(TrainConfig, path, TrainConfigError)   # both, errors prefixed with the file

The rules (each package keeps its own error class, a :class:`lifcore.errors.LifError`):

* a field whose type is a dataclass is a table (``[section]``); any other field is a key;
* unknown tables and keys are errors that name them (``node.uav_idx``) and list what the table has:
  a typo must not silently run the default; a key left out takes its default;
* a value must have its field's type: ``bool`` is not an ``int``; an ``int`` is accepted where a
  ``float`` is expected; a ``tuple[T, ...]`` (or fixed ``tuple[T1, T2]``) field takes a TOML list;
* a float must be finite unless its field allows NaN and infinities
  (``field(default=..., metadata={ALLOW_NONFINITE: True})``);
* what a dataclass's own ``__post_init__`` raises (its range checks) comes out as the caller's error.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

ALLOW_NONFINITE = "allow_nonfinite"  # field metadata key: this float may be NaN or infinite

_PLURAL = {str: "strings", int: "integers", float: "numbers", bool: "booleans"}


def read_toml(path: str | Path, what: str, error: type[Exception]) -> dict[str, Any]:
    """A TOML file as a dict; ``error`` (with ``what`` and the file in its message) if missing or invalid."""
    p = Path(path)
    if not p.is_file():
        raise error(f"{what} not found: {p}")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{p}: invalid TOML: {exc}") from None
    except OSError as exc:
        raise error(f"{what} {p} cannot be read: {exc}") from None


def is_table(t: Any) -> bool:
    """Whether a field type is a table (a dataclass)."""
    return isinstance(t, type) and dataclasses.is_dataclass(t)


def _type_name(t: Any) -> str:
    return getattr(t, "__name__", str(t))


def coerce(value: Any, t: Any, key: str, error: type[Exception], allow_nonfinite: bool = False) -> Any:
    """A TOML value checked against the field type ``t`` (rules in the module docstring); ``error`` naming
    ``key`` if it does not fit."""
    if get_origin(t) is tuple:
        args = get_args(t)
        variadic = len(args) == 2 and args[1] is Ellipsis
        if variadic:
            want = f"a list of {_PLURAL.get(args[0], _type_name(args[0]) + ' values')}"
        else:
            want = f"a list of {len(args)} values ({', '.join(_type_name(a) for a in args)})"
        if not isinstance(value, list | tuple) or (not variadic and len(value) != len(args)):
            raise error(f"{key} must be {want}, got {type(value).__name__} {value!r}")
        types = [args[0]] * len(value) if variadic else list(args)
        try:
            return tuple(coerce(v, a, f"{key}[{i}]", error, allow_nonfinite)
                         for i, (v, a) in enumerate(zip(value, types, strict=True)))
        except error:
            raise error(f"{key} must be {want}, got {type(value).__name__} {value!r}") from None
    if not isinstance(t, type):
        raise TypeError(f"{key}: field type {t!r} is not supported in a TOML config")
    if t is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if not isinstance(value, t) or (t in (int, float) and isinstance(value, bool)):
        raise error(f"{key} must be {t.__name__}, got {type(value).__name__} {value!r}")
    if t is float and not allow_nonfinite and not math.isfinite(value):
        raise error(f"{key} must be a finite number, got {value!r}")
    return value


def build(cls: type, raw: Mapping[str, Any], error: type[Exception], prefix: str = "") -> Any:
    """``cls`` (a dataclass) from a TOML table ``raw`` (``prefix``: its dotted name, "" at the top level).

    Raises ``error`` naming the dotted key: unknown tables or keys, a non-table where a table belongs, a value
    of the wrong type, or whatever the dataclasses' own checks raise (``ValueError``, ``TypeError``).
    """
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = [k for k in raw if k not in fields]
    if unknown:
        word = "table(s)" if all(is_table(hints[n]) for n in fields) else "key(s)"
        names = ", ".join(f"{prefix}.{k}" if prefix else k for k in sorted(unknown))
        has = f"[{prefix}] has" if prefix else "allowed:"
        raise error(f"unknown {word} {names}; {has} {', '.join(fields)}")
    kwargs: dict[str, Any] = {}
    for name, value in raw.items():
        t, key = hints[name], f"{prefix}.{name}" if prefix else name
        if is_table(t):
            if not isinstance(value, dict):
                raise error(f"{key} must be a table ([{key}]), got {type(value).__name__}")
            kwargs[name] = build(t, value, error, key)
        else:
            kwargs[name] = coerce(value, t, key, error, bool(fields[name].metadata.get(ALLOW_NONFINITE)))
    try:
        return cls(**kwargs)
    except error:
        raise
    except (ValueError, TypeError) as exc:  # a dataclass's own check (its message names the key)
        raise error(str(exc)) from None


def load_typed(cls: type, path: str | Path, error: type[Exception], what: str = "config file") -> Any:
    """``cls`` from the TOML file ``path``; every ``error`` names the file (and the dotted key)."""
    raw = read_toml(path, what, error)
    try:
        return build(cls, raw, error)
    except error as exc:
        raise error(f"{path}: {exc}") from None
