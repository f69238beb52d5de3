"""Named simulator settings and ``simulation_config(preset, overrides)``, which builds a
``SimulationConfig`` from a preset and field overrides (``evloc simulate --preset/--set``).

``PRESETS`` maps a name to the SimulationConfig fields it changes; every default is written once,
in ``SimulationConfig``, and a preset lists only what differs from it.

``"small"``: the camera and flight of the shipped small checkpoint's training data
(``python -m experiments.synthetic_data``) and of the demo's held-out sequence, which must match: the
network only knows this focal length, resolution, event density and pose rate.
160 x 128 px (focal ``0.8 * 160`` = 128 px, the default ``focal_ratio``), 20 poses/s (100 ms
windows overlapping by half), 0.5 m/s flight, one sample per pixel, renders at least 1 ms apart
and full frames every 10 ms with a 3-step refinement threshold (crossings in between are
interpolated linearly; ~10x cheaper than the defaults on textured scenes), no grayscale frames.
Scenes: plain faces (``texture_contrast`` 0: shading only), so the events come from where faces
meet or occlude, which is what a network that sees only depth can match (face textures of
contrast 0.3, data version 2 in docs/results.md, add events that no depth edge explains); LiDAR
map points every 3.5 cm (``map_spacing``), about 1.5 px apart at 3 m, so the depth input and the
supervised target flow cover ~4x the pixels of the 7 cm default (docs/results.md).
Focal 256 px (``focal_ratio`` 1.6, ``python -m experiments.synthetic_data --focal-ratio``) was tried: a
pixel of flow error costs half the angle, but from scratch the network learned far slower
(docs/results.md), so the shipped camera stays at 128 px.
"""

from __future__ import annotations

import dataclasses
import numbers
import types
import typing
from collections.abc import Mapping, Sequence

from evloc_jax.data.synthetic.config import SimulationConfig

_SMALL = dict(width=160, height=128, supersample=1, pose_rate_hz=20.0, speed=0.5,
              min_render_dt_us=1000, max_render_dt_us=10_000, max_log_step=3.0, grayscale=False,
              texture_contrast=0.0, map_spacing=0.035)
PRESETS: Mapping[str, Mapping[str, object]] = types.MappingProxyType({
    "default": types.MappingProxyType({}),
    "small": types.MappingProxyType(_SMALL),
    # the same field of view at twice the pixels per degree (focal 0.8 * 320 = 256 px)
    # (width 320 is SimulationConfig's default, so it is not listed)
    "large": types.MappingProxyType({**{k: v for k, v in _SMALL.items() if k != "width"},
                                     "height": 256}),
})

DESCRIPTIONS: Mapping[str, str] = types.MappingProxyType({
    "default": "SimulationConfig's defaults (the fields below)",
    "small": "the camera, flight and scenes the shipped checkpoint was trained on (and the demo's)",
    "large": "the small preset at 320 x 256 px (focal 256 px): the same view, 2x the pixels per degree",
})

_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")
_NONE = ("none", "null")


def field_types() -> dict[str, object]:
    """SimulationConfig's field name -> type (``int``, ``float | None``, ...), in field order."""
    hints = typing.get_type_hints(SimulationConfig)
    return {f.name: hints[f.name] for f in dataclasses.fields(SimulationConfig)}


class _Bad(Exception):
    """A value that does not fit a field's type; ``args[0]`` says what the field expects."""


def _expected(hint) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(hint) if a is not type(None)]
        return " or ".join([_expected(a) for a in inner] + ["none"])
    if origin is tuple:
        return f"{len(typing.get_args(hint))} comma-separated numbers"
    return {bool: "true or false", int: "an integer", float: "a number"}[hint]


def _convert(hint, value):
    """``value`` (text, or a Python value) as the type ``hint``; raises _Bad."""
    text = value.strip() if isinstance(value, str) else None
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        inner = [a for a in args if a is not type(None)]
        if type(None) in args and (value is None or (text is not None and text.lower() in _NONE)):
            return None
        if len(inner) != 1:
            raise TypeError(f"simulation_config: unsupported field type {hint}")
        try:
            return _convert(inner[0], value)
        except _Bad:
            raise _Bad(_expected(hint)) from None
    if origin is tuple:
        args = typing.get_args(hint)
        if text is not None:
            if text[:1] in "([" and text[-1:] in ")]":
                text = text[1:-1]
            items = text.split(",")
        elif isinstance(value, (tuple, list)):
            items = list(value)
        else:
            raise _Bad(_expected(hint))
        if len(items) != len(args):
            raise _Bad(_expected(hint))
        try:
            return tuple(_convert(a, v) for a, v in zip(args, items))
        except _Bad:
            raise _Bad(_expected(hint)) from None
    if hint is bool:
        if isinstance(value, bool):
            return value
        if text is not None and text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise _Bad(_expected(hint))
    if hint in (int, float):
        if isinstance(value, bool):
            raise _Bad(_expected(hint))
        if text is not None:
            try:
                return hint(text)
            except ValueError:
                raise _Bad(_expected(hint)) from None
        if isinstance(value, numbers.Integral) or (hint is float and isinstance(value, numbers.Real)):
            return hint(value)
        raise _Bad(_expected(hint))
    raise TypeError(f"simulation_config: unsupported field type {hint}")


def parse_field(name: str, value) -> object:
    """``value`` checked and converted for SimulationConfig field ``name``: text is parsed
    (``320``, ``0.5``, ``true``/``false``, ``none``, ``8,7,3``), other values are type-checked
    (an int for a float field is fine, a bool for an int field is not). One ValueError naming the
    field, the value and the known fields for an unknown field or a value of the wrong type."""
    types_ = field_types()
    known = ", ".join(types_)
    if name not in types_:
        raise ValueError(f"unknown SimulationConfig field {name!r} (value {value!r}); known fields: {known}")
    try:
        return _convert(types_[name], value)
    except _Bad as bad:
        raise ValueError(f"SimulationConfig field {name!r} expects {bad.args[0]}, got {value!r}; "
                         f"known fields: {known}") from None


def format_value(value) -> str:
    """A field value as ``--set`` text that ``parse_field`` reads back to the same value."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        return ",".join(format_value(v) for v in value)
    return repr(value)


def _items(overrides) -> list[tuple[str, object]]:
    if isinstance(overrides, Mapping):
        return list(overrides.items())
    if isinstance(overrides, str):
        overrides = [overrides]
    out = []
    for item in overrides:
        name, eq, value = str(item).partition("=")
        if not eq or not name.strip():
            raise ValueError(f"override {item!r} is not field=value; "
                             f"known fields: {', '.join(field_types())}")
        out.append((name.strip(), value))
    return out


def simulation_config(preset: str = "default",
                      overrides: Mapping[str, object] | Sequence[str] = ()) -> SimulationConfig:
    """The SimulationConfig of preset ``preset`` (a ``PRESETS`` name) with ``overrides`` applied:
    a mapping field -> value or a sequence of ``"field=value"`` texts (a later one wins), each
    parsed and type-checked by ``parse_field``. Raises ValueError for an unknown preset, an
    unknown field, a value of the wrong type, and (from SimulationConfig) a value out of range."""
    if preset not in PRESETS:
        raise ValueError(f"unknown simulation preset {preset!r}; known presets: {', '.join(PRESETS)}")
    values = {name: parse_field(name, v) for name, v in PRESETS[preset].items()}
    for name, v in _items(overrides):
        values[name] = parse_field(name, v)
    return SimulationConfig(**values)
