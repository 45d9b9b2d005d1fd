"""Shovel and material configuration files: shipped values, formats, Froude scaling, errors."""

from __future__ import annotations

import json
import math
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest

from hpinn.physics.config import (
    ConfigError,
    MaterialConfig,
    ShovelConfig,
    load_material,
    load_shovel,
)


def _write(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as TOML, JSON or YAML according to the suffix."""
    if path.suffix == ".json":
        path.write_text(json.dumps(data), encoding="utf-8")
    elif path.suffix in (".yaml", ".yml"):
        import yaml

        path.write_text(yaml.safe_dump(data), encoding="utf-8")
    else:
        lines = []
        for key, value in data.items():
            lines.append(f"{key} = {json.dumps(value)}")
        path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _good_shovel() -> dict[str, Any]:
    return load_shovel("prototype").to_dict()


def _good_material() -> dict[str, Any]:
    return load_material("ore").to_dict()


# --- shipped files -----------------------------------------------------------------------------


def test_prototype_matches_table_4_and_the_documented_sheave() -> None:
    p = load_shovel("prototype")
    assert p.name == "prototype"
    assert p.dipper_mass == pytest.approx(364.10)
    assert p.handle_mass == pytest.approx(129.38)
    assert p.handle_length == pytest.approx(1.98)
    assert p.dipper_length == pytest.approx(0.46)
    assert p.dipper_capacity == pytest.approx(0.16)
    # boom at 45° through O, O -> sheave = Lb_i = 2.13 m
    assert math.hypot(p.sheave_x, p.sheave_y) == pytest.approx(2.13, rel=1e-6)
    assert math.degrees(math.atan2(p.sheave_y, p.sheave_x)) == pytest.approx(45.0)


def test_wk55_file_is_the_froude_x7_scaling_of_the_prototype() -> None:
    wk55 = load_shovel("wk55")
    scaled = load_shovel("prototype").froude_scaled(7.0, name="wk55")
    for f in fields(ShovelConfig):
        a, b = getattr(wk55, f.name), getattr(scaled, f.name)
        if isinstance(a, float):
            assert a == pytest.approx(b, rel=1e-6), f.name
    # and it carries the published WK-55 drive limits (Bi et al. 2020, Table 2)
    assert wk55.hoist_force_max == pytest.approx(1_987_000.0)
    assert wk55.crowd_force_max == pytest.approx(1_002_000.0)
    assert (wk55.hoist_speed_max, wk55.crowd_speed_max) == pytest.approx((1.76, 0.76))
    assert (wk55.hoist_accel_max, wk55.crowd_accel_max) == pytest.approx((0.8, 0.5))


def test_shipped_materials_are_froude_similar() -> None:
    ore, small = load_material("ore"), load_material("ore-1to7")
    scaled = small.froude_scaled(7.0)
    assert scaled.cohesion == pytest.approx(ore.cohesion)
    assert scaled.density == ore.density
    assert small.internal_friction == pytest.approx(math.radians(35.0))
    assert (small.external_friction, small.cutting_angle) == (
        ore.external_friction,
        ore.cutting_angle,
    )


def test_froude_scaling_rules() -> None:
    p = load_shovel("prototype")
    lam = 3.0
    s = p.froude_scaled(lam)
    assert s.handle_length == pytest.approx(lam * p.handle_length)
    assert s.sheave_y == pytest.approx(lam * p.sheave_y)
    assert s.dipper_mass == pytest.approx(lam**3 * p.dipper_mass)
    assert s.dipper_capacity == pytest.approx(lam**3 * p.dipper_capacity)
    assert s.hoist_force_max == pytest.approx(lam**3 * (p.hoist_force_max or 0.0))
    assert s.crowd_speed_max == pytest.approx(math.sqrt(lam) * (p.crowd_speed_max or 0.0))
    assert s.hoist_accel_max == pytest.approx(p.hoist_accel_max or 0.0)
    assert s.gravity == p.gravity
    assert s.froude_scaled(1.0 / lam).dipper_width == pytest.approx(p.dipper_width)
    with pytest.raises(ValueError, match="lam"):
        p.froude_scaled(0.0)
    with pytest.raises(ValueError, match="lam"):
        load_material("ore").froude_scaled(-2.0)


@pytest.mark.parametrize("suffix", [".toml", ".json", ".yaml", ".yml"])
def test_every_format_loads_the_same_shovel_and_material(tmp_path: Path, suffix: str) -> None:
    shovel = load_shovel(_write(tmp_path / f"s{suffix}", _good_shovel()))
    assert shovel == load_shovel("prototype")
    material = load_material(_write(tmp_path / f"m{suffix}", _good_material()))
    assert material.cohesion == load_material("ore").cohesion
    assert material.cutting_angle == pytest.approx(load_material("ore").cutting_angle)


def test_dict_round_trip_and_name_default(tmp_path: Path) -> None:
    p = load_shovel("wk55")
    assert ShovelConfig.from_dict(p.to_dict()) == p
    m = load_material("ore")
    back = MaterialConfig.from_dict(m.to_dict())
    assert back.name == m.name
    assert back.internal_friction == pytest.approx(m.internal_friction, rel=1e-15)
    data = _good_shovel()
    del data["name"]
    assert load_shovel(_write(tmp_path / "my-shovel.toml", data)).name == "my-shovel"
    data = _good_shovel()
    for key in ("hoist_force_max", "gravity"):
        del data[key]
    loaded = ShovelConfig.from_dict(data)
    assert loaded.hoist_force_max is None
    assert loaded.gravity == 9.81
    assert "hoist_force_max" not in loaded.to_dict()


# --- bad files ---------------------------------------------------------------------------------

SHOVEL_CASES: list[tuple[str, Any, str]] = [
    # (key, value or "DELETE", text that the message must contain besides the key)
    ("handle_mass", "DELETE", "missing required key: give a number in kg"),
    ("sheave_y", "DELETE", "missing required key: give a number in m"),
    ("handle_mass", "heavy", "kg"),
    ("dipper_length", True, "m"),
    ("dipper_mass", -5.0, "kg"),
    ("handle_length", 0.0, "m"),
    ("dipper_capacity", -0.1, "m³"),
    ("hoist_force_max", -1.0, "N"),
    ("crowd_speed_max", 0.0, "m/s"),
    ("hoist_accel_max", "fast", "m/s²"),
    ("gravity", 0.0, "m/s²"),
    ("boom_angle", 45.0, "unknown key"),
]


@pytest.mark.parametrize(("key", "value", "expected"), SHOVEL_CASES)
def test_bad_shovel_file_names_the_key_and_unit(
    tmp_path: Path, key: str, value: Any, expected: str
) -> None:
    data = _good_shovel()
    if value == "DELETE":
        del data[key]
    else:
        data[key] = value
    path = _write(tmp_path / "bad.json", data)
    with pytest.raises(ConfigError) as info:
        load_shovel(path)
    message = str(info.value)
    assert str(path) in message
    assert f"'{key}'" in message
    assert expected in message
    assert info.value.key == key


def test_sheave_at_o_is_rejected() -> None:
    data = _good_shovel()
    data["sheave_x"] = data["sheave_y"] = 0.0
    with pytest.raises(ConfigError, match="sheave_x"):
        ShovelConfig.from_dict(data)


MATERIAL_CASES: list[tuple[str, Any, str]] = [
    ("density", "DELETE", "missing required key: give a number in kg/m³"),
    ("density", 0.0, "kg/m³"),
    ("cohesion", -1.0, "Pa"),
    ("cohesion", "stiff", "Pa"),
    ("internal_friction_deg", 90.0, "degrees"),
    ("internal_friction_deg", 0.0, "degrees"),
    ("external_friction_deg", -3.0, "degrees"),
    ("cutting_angle_deg", 180.0, "degrees"),
    ("cutting_angle_deg", 130.0, "< 180"),  # 130 + 20 + 35 >= 180: no admissible wedge
    ("cutting_angle", 0.8, "unknown key"),  # radians key is not a file key
]


@pytest.mark.parametrize(("key", "value", "expected"), MATERIAL_CASES)
def test_bad_material_file_names_the_key_and_unit(
    tmp_path: Path, key: str, value: Any, expected: str
) -> None:
    data = _good_material()
    if value == "DELETE":
        del data[key]
    else:
        data[key] = value
    path = _write(tmp_path / "bad.toml", data)
    with pytest.raises(ConfigError) as info:
        load_material(path)
    message = str(info.value)
    assert str(path) in message
    assert f"'{key}'" in message
    assert expected in message


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_shovel(tmp_path / "absent.toml")
    with pytest.raises(ConfigError, match="not a shipped shovel"):
        load_shovel("wk56")
    with pytest.raises(ConfigError, match="not a shipped material"):
        load_material("granite")
    bad_suffix = tmp_path / "s.ini"
    bad_suffix.write_text("handle_mass = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="unknown file type"):
        load_shovel(bad_suffix)
    broken = tmp_path / "s.toml"
    broken.write_text("handle_mass = = 1\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="cannot parse TOML"):
        load_shovel(broken)
    broken_json = tmp_path / "s.json"
    broken_json.write_text("{", encoding="utf-8")
    with pytest.raises(ConfigError, match="cannot parse JSON"):
        load_shovel(broken_json)
    listing = tmp_path / "s.yaml"
    listing.write_text("- 1\n- 2\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="table/object"):
        load_shovel(listing)


def test_direct_construction_validates() -> None:
    with pytest.raises(ConfigError, match="'dipper_width'"):
        ShovelConfig(
            name="x",
            handle_mass=1.0,
            handle_length=1.0,
            dipper_mass=1.0,
            dipper_length=1.0,
            dipper_width=-1.0,
            dipper_capacity=1.0,
            sheave_x=1.0,
            sheave_y=1.0,
        )
    with pytest.raises(ConfigError, match="'internal_friction_deg'"):
        MaterialConfig(
            name="x",
            density=1.0,
            cohesion=0.0,
            internal_friction=2.0,  # rad, > 90°
            external_friction=0.1,
            cutting_angle=0.5,
        )
