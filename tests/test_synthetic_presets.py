"""Named simulator presets and ``simulation_config``: field overrides parsed and type-checked."""

from __future__ import annotations

import dataclasses

import pytest

from evloc_jax.data.synthetic import SimulationConfig
from evloc_jax.data.synthetic.presets import (
    DESCRIPTIONS,
    PRESETS,
    field_types,
    format_value,
    parse_field,
    simulation_config,
)

# the camera and flight the shipped checkpoint was trained on, written out in full
SHIPPED = dict(width=160, height=128, supersample=1, pose_rate_hz=20.0, speed=0.5, min_render_dt_us=1000,
               max_render_dt_us=10_000, max_log_step=3.0, grayscale=False, texture_contrast=0.0,
               map_spacing=0.035, focal_ratio=0.8)


def test_default_and_small_presets():
    assert simulation_config() == simulation_config("default") == SimulationConfig()
    small = simulation_config("small")
    assert small == SimulationConfig(**SHIPPED)
    assert (small.width, small.height) == (160, 128) and small.intrinsics[:2] == (128.0, 128.0)
    assert small.duration == 2.0 and small.right_camera  # not part of the preset


def test_presets_list_only_what_differs_from_the_defaults():
    defaults = SimulationConfig()
    assert set(PRESETS) == set(DESCRIPTIONS) >= {"default", "small"}
    assert dict(PRESETS["default"]) == {}
    for name, values in PRESETS.items():
        assert set(values) <= set(field_types()), name
        same = [k for k, v in values.items() if getattr(defaults, k) == v]
        assert not same, f"preset {name} repeats the defaults of {same}"
    with pytest.raises(TypeError):
        PRESETS["small"]["width"] = 1  # read-only


def test_overrides_are_parsed_by_field_type():
    cfg = simulation_config("small", ["width=200", "duration=1", "right_camera=false", "orbit_radius=none",
                                      "room_size=8, 7,3", "supersample=2", "width=192"])
    assert cfg.width == 192 and cfg.height == 128  # a later override wins; the rest stays the preset's
    assert cfg.duration == 1.0 and type(cfg.duration) is float
    assert cfg.right_camera is False and cfg.orbit_radius is None and cfg.supersample == 2
    assert cfg.room_size == (8.0, 7.0, 3.0) and all(type(v) is float for v in cfg.room_size)
    same = simulation_config("small", {"width": 192, "duration": 1, "right_camera": False, "orbit_radius": None,
                                       "room_size": [8, 7, 3], "supersample": 2})
    assert same == cfg
    assert simulation_config(overrides=["orbit_radius=2.5", "room_size=(9,8,3)", "grayscale=No"]) == \
        SimulationConfig(orbit_radius=2.5, room_size=(9.0, 8.0, 3.0), grayscale=False)
    assert simulation_config(overrides="hot_pixels=3").hot_pixels == 3


@pytest.mark.parametrize("overrides, words", [
    (["widht=200"], ["'widht'", "'200'", "unknown"]),
    (["width=3.5"], ["'width'", "'3.5'", "an integer"]),
    (["width="], ["'width'", "''", "an integer"]),
    ({"width": True}, ["'width'", "True", "an integer"]),
    ({"width": 200.0}, ["'width'", "200.0", "an integer"]),
    (["speed=fast"], ["'speed'", "'fast'", "a number"]),
    (["right_camera=maybe"], ["'right_camera'", "'maybe'", "true or false"]),
    ({"grayscale": 1}, ["'grayscale'", "1", "true or false"]),
    (["orbit_radius=far"], ["'orbit_radius'", "'far'", "a number or none"]),
    (["room_size=8,7"], ["'room_size'", "'8,7'", "3 comma-separated numbers or none"]),
    (["room_size=8,7,x"], ["'room_size'", "'8,7,x'", "3 comma-separated numbers or none"]),
    ({"room_size": 8.0}, ["'room_size'", "8.0", "3 comma-separated numbers or none"]),
    (["width"], ["'width'", "field=value"]),
    (["=3"], ["'=3'", "field=value"]),
])
def test_unknown_or_ill_typed_override_names_field_value_and_known_fields(overrides, words):
    with pytest.raises(ValueError) as err:
        simulation_config("small", overrides)
    msg = str(err.value)
    for w in words:
        assert w in msg, (w, msg)
    assert "known fields: width, height, duration," in msg and "pose_rate_hz" in msg


def test_unknown_preset_and_out_of_range_values():
    with pytest.raises(ValueError, match=r"unknown simulation preset 'tiny'; known presets: default, small"):
        simulation_config("tiny")
    with pytest.raises(ValueError, match="resolution -5x240"):
        simulation_config(overrides=["width=-5"])
    with pytest.raises(ValueError, match="duration = nan is not finite"):
        simulation_config(overrides=["duration=nan"])


def test_formatted_values_parse_back_to_the_same_value():
    configs = [simulation_config(p) for p in PRESETS]
    configs.append(SimulationConfig(orbit_radius=2.0, room_size=(9.0, 8.0, 3.0), right_camera=False))
    for cfg in configs:
        for f in dataclasses.fields(cfg):
            v = getattr(cfg, f.name)
            back = parse_field(f.name, format_value(v))
            assert back == v and type(back) is type(v), (f.name, v, format_value(v))
    assert format_value((9.0, 8.0, 3.0)) == "9.0,8.0,3.0" and format_value(None) == "none"
