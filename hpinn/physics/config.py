"""Shovel and material configurations: frozen dataclasses loaded from TOML, JSON or YAML files.

One module (over 400 lines): the two configurations share one file reader, key checker, error
and Froude scaling rules.

A configuration is data, not code (conventions §2). Files hold SI values; angles are in degrees only
where the key ends in ``_deg`` and are converted to radians inside the dataclasses. Two shovels
ship with the package (``"prototype"``, the paper's 1:7 model of Table 4, and ``"wk55"``, its
Froude ×7 scaling) and two materials (``"ore"`` for the WK-55 and ``"ore-1to7"``, its Froude
scaling for the prototype); see ``docs/physics.md`` for every assumption behind their numbers.

Froude similarity (scale factor λ on lengths, same gravity and material density): lengths ×λ,
areas ×λ², volumes and masses ×λ³, times and speeds ×√λ, accelerations ×1, forces ×λ³,
stresses (cohesion) ×λ, angles ×1.

Every error is a :class:`ConfigError` naming the file (or ``<dict>``), the key and the expected
unit.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

__all__ = [
    "SHIPPED_MATERIALS",
    "SHIPPED_SHOVELS",
    "ConfigError",
    "MaterialConfig",
    "ShovelConfig",
    "load_material",
    "load_shovel",
]

SHIPPED_SHOVELS: tuple[str, ...] = ("prototype", "wk55")
SHIPPED_MATERIALS: tuple[str, ...] = ("ore", "ore-1to7")

_DICT_SOURCE = "<dict>"


class ConfigError(ValueError):
    """A configuration file or mapping is invalid.

    Attributes:
        source: the file path, or ``"<dict>"`` for an in-memory mapping.
        key: the offending key, or None for a whole-file problem.
    """

    def __init__(self, source: str, key: str | None, message: str) -> None:
        where = f"{source}: key '{key}'" if key is not None else source
        super().__init__(f"{where}: {message}")
        self.source = source
        self.key = key
        self.detail = message


# --------------------------------------------------------------------------------------------
# Field descriptions: file key -> (unit, kind). Kinds drive validation and Froude scaling.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Spec:
    unit: str
    kind: str  # "mass", "length", "volume", "force", "speed", "accel", "gravity", "coord"
    required: bool = True


_SHOVEL_SPECS: dict[str, _Spec] = {
    "handle_mass": _Spec("kg", "mass"),
    "handle_length": _Spec("m", "length"),
    "dipper_mass": _Spec("kg", "mass"),
    "dipper_length": _Spec("m", "length"),
    "dipper_width": _Spec("m", "length"),
    "dipper_capacity": _Spec("m³", "volume"),
    "sheave_x": _Spec("m", "coord"),
    "sheave_y": _Spec("m", "coord"),
    "gravity": _Spec("m/s²", "gravity", required=False),
    "hoist_force_max": _Spec("N", "force", required=False),
    "crowd_force_max": _Spec("N", "force", required=False),
    "hoist_speed_max": _Spec("m/s", "speed", required=False),
    "crowd_speed_max": _Spec("m/s", "speed", required=False),
    "hoist_accel_max": _Spec("m/s²", "accel", required=False),
    "crowd_accel_max": _Spec("m/s²", "accel", required=False),
}

_FROUDE_EXPONENT: dict[str, float] = {
    "mass": 3.0,
    "length": 1.0,
    "coord": 1.0,
    "volume": 3.0,
    "force": 3.0,
    "speed": 0.5,
    "accel": 0.0,
    "gravity": 0.0,
}

_TEXT_KEYS = ("name", "description")


def _read_mapping(path: Path) -> dict[str, Any]:
    """Parse a TOML, JSON or YAML file into a mapping (the suffix chooses the parser)."""
    source = str(path)
    suffix = path.suffix.lower()
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(source, None, "file not found") from None
    except OSError as exc:
        raise ConfigError(source, None, f"cannot read the file ({exc})") from exc
    try:
        if suffix == ".toml":
            data: Any = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml  # deferred: only YAML files need PyYAML (a dependency)

            data = yaml.safe_load(text)
        else:
            raise ConfigError(
                source, None, f"unknown file type '{suffix}': use .toml, .json, .yaml or .yml"
            )
    except ConfigError:
        raise
    except Exception as exc:  # parser errors of three libraries
        raise ConfigError(source, None, f"cannot parse {suffix[1:].upper()}: {exc}") from exc
    if not isinstance(data, Mapping):
        raise ConfigError(source, None, "the file must hold a table/object of key = value pairs")
    return dict(data)


def _number(source: str, key: str, value: Any, unit: str) -> float:
    """A finite real number, else ConfigError naming the key and its unit."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(
            source, key, f"expected a number in {unit}, got {type(value).__name__} {value!r}"
        )
    number = float(value)
    if not math.isfinite(number):
        raise ConfigError(source, key, f"expected a finite number in {unit}, got {value!r}")
    return number


def _text(source: str, key: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ConfigError(source, key, f"expected a string, got {type(value).__name__}")
    return value


def _check_keys(
    source: str,
    data: Mapping[str, Any],
    known: tuple[str, ...],
    required: Mapping[str, str],
) -> None:
    """Unknown keys and missing required keys (``required``: key -> its unit)."""
    for key in data:
        if key not in known:
            raise ConfigError(
                source, str(key), f"unknown key; known keys are: {', '.join(sorted(known))}"
            )
    for key, unit in required.items():
        if key not in data:
            raise ConfigError(source, key, f"missing required key: give a number in {unit}")


def _check_lambda(lam: float) -> float:
    if isinstance(lam, bool) or not isinstance(lam, int | float) or not math.isfinite(lam):
        raise ValueError(f"froude_scaled: lam must be a finite positive number, got {lam!r}")
    if lam <= 0:
        raise ValueError(f"froude_scaled: lam must be > 0, got {lam!r}")
    return float(lam)


# --------------------------------------------------------------------------------------------
# Shovel
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ShovelConfig:
    """Geometry, masses and drive limits of a cable shovel's front end (SI units; conventions §2).

    Frame: origin at the crowd-gear axis O, x horizontal toward the bank, y up.

    Attributes:
        name: identifier recorded in datasets and checkpoints.
        handle_mass: m_b, mass of the dipper handle (kg).
        handle_length: L_b, length of the handle, spanning [r − L_b, r] along it (m).
        dipper_mass: m_0, mass of the empty dipper (kg).
        dipper_length: L_d, from the handle/dipper joint (bail point) to the teeth (m).
        dipper_width: ω, cutting width of the dipper (m).
        dipper_capacity: heaped volume of the dipper (m³).
        sheave_x: x of the boom-point sheave S relative to O (m).
        sheave_y: y of the boom-point sheave S relative to O (m).
        gravity: g (m/s²).
        hoist_force_max: rated hoist-rope pull (N), None when unknown.
        crowd_force_max: rated crowd force (N), None when unknown.
        hoist_speed_max: rated rope speed (m/s), None when unknown.
        crowd_speed_max: rated handle speed (m/s), None when unknown.
        hoist_accel_max: rated rope acceleration (m/s²), None when unknown.
        crowd_accel_max: rated handle acceleration (m/s²), None when unknown.
        description: free text.
    """

    name: str
    handle_mass: float
    handle_length: float
    dipper_mass: float
    dipper_length: float
    dipper_width: float
    dipper_capacity: float
    sheave_x: float
    sheave_y: float
    gravity: float = 9.81
    hoist_force_max: float | None = None
    crowd_force_max: float | None = None
    hoist_speed_max: float | None = None
    crowd_speed_max: float | None = None
    hoist_accel_max: float | None = None
    crowd_accel_max: float | None = None
    description: str = ""

    KEYS: ClassVar[tuple[str, ...]] = tuple(_SHOVEL_SPECS)

    def __post_init__(self) -> None:
        _validate_shovel(self, _DICT_SOURCE)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = _DICT_SOURCE) -> ShovelConfig:
        """Build from file keys (SI; see the class attributes). ``name`` defaults to ``source``.

        Raises:
            ConfigError: unknown or missing key, non-number, non-positive mass/length/limit.
        """
        _check_keys(
            source,
            data,
            known=(*_TEXT_KEYS, *_SHOVEL_SPECS),
            required={k: s.unit for k, s in _SHOVEL_SPECS.items() if s.required},
        )
        values: dict[str, Any] = {}
        for key, spec in _SHOVEL_SPECS.items():
            if key in data:
                values[key] = _number(source, key, data[key], spec.unit)
        name = _text(source, "name", data["name"]) if "name" in data else Path(source).stem
        description = _text(source, "description", data.get("description", ""))
        try:
            return cls(name=name, description=description, **values)
        except ConfigError as exc:  # re-raise naming the file instead of <dict>
            raise ConfigError(source, exc.key, exc.detail) from None

    def to_dict(self) -> dict[str, Any]:
        """File keys -> values (SI); optional limits that are None are left out."""
        out: dict[str, Any] = {"name": self.name}
        if self.description:
            out["description"] = self.description
        for key in _SHOVEL_SPECS:
            value = getattr(self, key)
            if value is not None:
                out[key] = value
        return out

    def froude_scaled(self, lam: float, name: str | None = None) -> ShovelConfig:
        """The Froude-similar shovel scaled by ``lam`` (λ) in length.

        Lengths and the sheave position ×λ, masses and capacity ×λ³, forces ×λ³, speeds ×√λ,
        accelerations and gravity ×1 (conventions §2).

        Args:
            lam: length scale factor λ (> 0).
            name: name of the result; default ``"<name>-x<λ>"``.
        """
        lam = _check_lambda(lam)
        changes: dict[str, Any] = {
            "name": name if name is not None else f"{self.name}-x{lam:g}",
            "description": f"Froude scaling x{lam:g} of {self.name}",
        }
        for key, spec in _SHOVEL_SPECS.items():
            value = getattr(self, key)
            if value is not None:
                changes[key] = value * lam ** _FROUDE_EXPONENT[spec.kind]
        return replace(self, **changes)

    @property
    def empty_front_end_mass(self) -> float:
        """m_b + m_0 (kg)."""
        return self.handle_mass + self.dipper_mass


def _validate_shovel(config: ShovelConfig, source: str) -> None:
    for key, spec in _SHOVEL_SPECS.items():
        value = getattr(config, key)
        if value is None:
            if spec.required:
                raise ConfigError(source, key, f"missing required value in {spec.unit}")
            continue
        number = _number(source, key, value, spec.unit)
        if spec.kind != "coord" and number <= 0:
            raise ConfigError(source, key, f"must be > 0 {spec.unit}, got {number!r}")
    if math.hypot(config.sheave_x, config.sheave_y) == 0.0:
        raise ConfigError(
            source, "sheave_x", "the sheave S (sheave_x, sheave_y) in m must not coincide with O"
        )


# --------------------------------------------------------------------------------------------
# Material
# --------------------------------------------------------------------------------------------

# file key -> (attribute, unit, lower bound, upper bound, lower bound inclusive)
_MATERIAL_NUMBERS: dict[str, tuple[str, str, float, float, bool]] = {
    "density": ("density", "kg/m³", 0.0, math.inf, False),
    "cohesion": ("cohesion", "Pa", 0.0, math.inf, True),
    "internal_friction_deg": ("internal_friction", "degrees", 0.0, 90.0, False),
    "external_friction_deg": ("external_friction", "degrees", 0.0, 90.0, True),
    "cutting_angle_deg": ("cutting_angle", "degrees", 0.0, 180.0, False),
}


@dataclass(frozen=True)
class MaterialConfig:
    """Mechanical properties of the dug material (SI, radians inside; conventions §2-3).

    Attributes:
        name: identifier.
        density: γ, bulk density of the material (kg/m³) (the paper's "specific mass").
        cohesion: c (Pa).
        internal_friction: φ, internal friction angle (rad), in (0, π/2).
        external_friction: δ, soil-steel friction angle (rad), in [0, π/2).
        cutting_angle: β, rake angle of the dipper teeth to the horizontal (rad), in (0, π).
        description: free text.

    β + δ + φ < π is required, else no trial wedge is admissible (conventions §3).
    """

    name: str
    density: float
    cohesion: float
    internal_friction: float
    external_friction: float
    cutting_angle: float
    description: str = ""

    KEYS: ClassVar[tuple[str, ...]] = tuple(_MATERIAL_NUMBERS)

    def __post_init__(self) -> None:
        _validate_material(self, _DICT_SOURCE)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str = _DICT_SOURCE) -> MaterialConfig:
        """Build from file keys (``density``, ``cohesion``, ``*_deg`` angles in degrees).

        Raises:
            ConfigError: unknown or missing key, non-number, value out of range.
        """
        _check_keys(
            source,
            data,
            known=(*_TEXT_KEYS, *_MATERIAL_NUMBERS),
            required={k: unit for k, (_, unit, *_) in _MATERIAL_NUMBERS.items()},
        )
        values: dict[str, Any] = {}
        for key, (attr, unit, _, _, _) in _MATERIAL_NUMBERS.items():
            number = _number(source, key, data[key], unit)
            _check_range(source, key, number)
            values[attr] = math.radians(number) if key.endswith("_deg") else number
        name = _text(source, "name", data["name"]) if "name" in data else Path(source).stem
        description = _text(source, "description", data.get("description", ""))
        try:
            return cls(name=name, description=description, **values)
        except ConfigError as exc:  # re-raise naming the file instead of <dict>
            raise ConfigError(source, exc.key, exc.detail) from None

    def to_dict(self) -> dict[str, Any]:
        """File keys -> values (SI, degrees for ``*_deg``)."""
        out: dict[str, Any] = {"name": self.name}
        if self.description:
            out["description"] = self.description
        for key, (attr, *_) in _MATERIAL_NUMBERS.items():
            value = getattr(self, attr)
            out[key] = math.degrees(value) if key.endswith("_deg") else value
        return out

    def froude_scaled(self, lam: float, name: str | None = None) -> MaterialConfig:
        """The material that keeps Froude similarity at length scale λ: cohesion ×λ.

        Density and angles are unchanged (conventions §3).
        """
        lam = _check_lambda(lam)
        return replace(
            self,
            name=name if name is not None else f"{self.name}-x{lam:g}",
            description=f"Froude scaling x{lam:g} of {self.name}",
            cohesion=self.cohesion * lam,
        )


def _check_range(source: str, key: str, number: float) -> None:
    _, unit, low, high, low_inclusive = _MATERIAL_NUMBERS[key]
    too_low = number < low if low_inclusive else number <= low
    if too_low or number >= high:
        bracket = "[" if low_inclusive else "("
        raise ConfigError(
            source, key, f"must lie in {bracket}{low:g}, {high:g}) {unit}, got {number!r}"
        )


def _validate_material(config: MaterialConfig, source: str) -> None:
    for key, (attr, unit, *_) in _MATERIAL_NUMBERS.items():
        value = _number(source, key, getattr(config, attr), unit)
        _check_range(source, key, math.degrees(value) if key.endswith("_deg") else value)
    total = config.cutting_angle + config.external_friction + config.internal_friction
    if total >= math.pi:
        raise ConfigError(
            source,
            "cutting_angle_deg",
            "cutting_angle_deg + external_friction_deg + internal_friction_deg must be < 180 "
            f"degrees (no admissible failure wedge otherwise), got {math.degrees(total):g}",
        )


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------


def _resolve(name_or_path: str | Path, folder: str, shipped: tuple[str, ...]) -> Path:
    if isinstance(name_or_path, str) and name_or_path in shipped:
        root = resources.files("hpinn") / "configs" / folder / f"{name_or_path}.toml"
        return Path(str(root))
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        raise ConfigError(
            str(name_or_path),
            None,
            f"not a shipped {folder[:-1]} ({', '.join(shipped)}) and not a file path",
        )
    return path


def load_shovel(name_or_path: str | Path) -> ShovelConfig:
    """Load a shovel: a shipped name (``"prototype"``, ``"wk55"``) or a TOML/JSON/YAML path.

    Raises:
        ConfigError: naming the file, the key and the expected unit.
    """
    path = _resolve(name_or_path, "shovels", SHIPPED_SHOVELS)
    return ShovelConfig.from_dict(_read_mapping(path), source=str(path))


def load_material(name_or_path: str | Path) -> MaterialConfig:
    """Load a material: a shipped name (``"ore"``, ``"ore-1to7"``) or a TOML/JSON/YAML path.

    Raises:
        ConfigError: naming the file, the key and the expected unit.
    """
    path = _resolve(name_or_path, "materials", SHIPPED_MATERIALS)
    return MaterialConfig.from_dict(_read_mapping(path), source=str(path))
