"""Option records: frozen dataclasses read from and written to plain values (TOML, JSON).

Every settings section of the project is a frozen dataclass owned by the module it configures
(``data.config.DataConfig``, ``models.config.RAFTConfig``, ...). This module is the one
machinery that turns a table of plain values into such a record and back:

    record = from_table(DataConfig, {"crop": [128, 160]}, section="data", source="a.toml")
    to_plain(record) -> {"crop": [128, 160], ...};  differences(a_plain, b_plain) -> ["data.crop: ..."]

Values are checked against the field annotations (bool, int, float, str, ``X | None``, tuples of
fixed or any length); lists become tuples so that a record is hashable and can be a static
argument of ``jax.jit``. A record validates its own values in ``__post_init__``; the
``ValueError`` it raises is prefixed here with the file and section. Imports nothing of the
project, so every layer may use it.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """``value`` checked against the annotation ``tp``, lists turned into tuples; ValueError
    naming ``key`` and ``source`` when it does not fit."""

    def bad(expected: str) -> ValueError:
        return ValueError(f"{source}: {key} must be {expected}, got {value!r}")

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return coerce(value, rest[0], key, source)
        raise TypeError(f"unsupported annotation {tp} for {key}")  # a bug, not bad input
    if tp is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise bad("a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], f"{key}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise bad(f"a list of {len(args)} values ({', '.join(_type_name(a) for a in args)})")
        return tuple(coerce(v, a, f"{key}[{i}]", source) for i, (v, a) in enumerate(zip(value, args)))
    raise TypeError(f"unsupported annotation {tp} for {key}")  # a bug in a record, not bad input


def field_names(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def from_table(cls: type, values: dict, *, section: str, source: str, fixed: dict | None = None):
    """A ``cls`` record from the table ``values`` of ``[section]`` in ``source``.

    ``fixed``: fields whose value is derived from other sections (e.g. the network's event
    channels from the data's representation); the table may repeat such a field only with the
    derived value (as a saved configuration does), anything else is a ValueError naming both.
    """
    if not isinstance(values, dict):
        raise ValueError(f"{source}: [{section}] must be a table (section)")
    hints = typing.get_type_hints(cls)
    known = field_names(cls)
    fixed = dict(fixed or {})
    kwargs = {}
    for key, value in values.items():
        if key not in known:
            raise ValueError(f"{source}: unknown key {section}.{key}; known keys of [{section}]: "
                             f"{', '.join(sorted(k for k in known if k not in fixed))}")
        value = coerce(value, hints[key], f"{section}.{key}", source)
        if key in fixed and value != fixed[key]:
            raise ValueError(f"{source}: {section}.{key} = {to_plain(value)!r} but it is derived, "
                             f"and the rest of the configuration gives {to_plain(fixed[key])!r}; "
                             f"drop {section}.{key}")
        kwargs[key] = value
    kwargs.update(fixed)
    try:
        return cls(**kwargs)
    except ValueError as err:
        raise ValueError(f"{source}: [{section}] {err}") from None


def to_plain(x: Any) -> Any:
    """Nested plain values (records and tuples as dicts and lists): JSON- and TOML-friendly."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: to_plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, (tuple, list)):
        return [to_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: to_plain(v) for k, v in x.items()}
    return x


def differences(a: dict, b: dict, ignore: tuple[str, ...] = (), prefix: str = "") -> list[str]:
    """Lines ``"section.key: a_value != b_value"`` for every leaf where two plain dicts differ
    (a key missing on one side shows as None there); keys in ``ignore`` are skipped."""
    out = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}{key}"
        va, vb = a.get(key), b.get(key)
        if name in ignore:
            continue
        if isinstance(va, dict) and isinstance(vb, dict):
            out += differences(va, vb, ignore, prefix=f"{name}.")
        elif va != vb:
            out.append(f"{name}: {va!r} != {vb!r}")
    return out


def check(condition: bool, message: str) -> None:
    """Raise ValueError(message) unless ``condition``: the one-line checks of ``__post_init__``."""
    if not condition:
        raise ValueError(message)
