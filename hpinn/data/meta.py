"""Dataset metadata: the JSON object stored under the key ``hpinn`` (conventions §4).

In Parquet it is the schema key-value metadata entry ``hpinn``; in CSV it is the sidecar file
``<file>.meta.json``. The object::

    {
      "format_version": 1,
      "shovel":   {... ShovelConfig.to_dict() ...}  or a shipped name, e.g. "wk55",
      "material": {... MaterialConfig.to_dict() ...} or a shipped name, e.g. "ore",
      "dt": 0.1,                  # nominal sampling interval (s); null if cycles differ
      "noise": 0.10,              # noise amplitude a as a fraction (±10 %); null if unknown
      "seed": 0,                  # generator seed; null for measured data
      "generator_version": "hpinn.simulate 0.1.0",   # null for measured data
      "split": {"train": [...], "test": [...]},      # cycle ids; null if none recorded
      "extra": {...}              # free-form provenance (the simulator's settings)
    }

``shovel`` and ``material`` are required; every other key is optional. Keys this format does
not know (files written by other tools carry their own) are kept verbatim in
`DatasetMeta.foreign`, written back unchanged, and reported: `DatasetMeta.foreign_report`
names them, with the known key a misspelt one probably meant (``nosie`` -> ``noise``); the
CLI prints it on stderr. Only known keys with wrong values are errors. The writer always
stores the full configuration objects, never a name, so a file stays valid when shipped
configs change.
"""

from __future__ import annotations

import difflib
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, TypeVar

from hpinn.data._errors import DatasetError
from hpinn.physics.config import (
    SHIPPED_MATERIALS,
    SHIPPED_SHOVELS,
    ConfigError,
    MaterialConfig,
    ShovelConfig,
    load_material,
    load_shovel,
)

__all__ = ["FORMAT_VERSION", "META_KEY", "DatasetMeta", "Split"]

#: Key of the metadata entry (Parquet key-value metadata / top level of the CSV sidecar).
META_KEY: Final = "hpinn"
#: Version of the metadata layout written by this module.
FORMAT_VERSION: Final = 1

_KNOWN_KEYS: Final = frozenset(
    {"format_version", "shovel", "material", "dt", "noise", "seed", "generator_version", "split"}
    | {"extra"}
)


@dataclass(frozen=True)
class Split:
    """Train/test partition of a dataset's cycles, by cycle id.

    Attributes:
        train: ids of the training cycles, in dataset order.
        test: ids of the test cycles, in dataset order.
    """

    train: tuple[str, ...]
    test: tuple[str, ...]

    def to_dict(self) -> dict[str, list[str]]:
        return {"train": list(self.train), "test": list(self.test)}


@dataclass(frozen=True)
class DatasetMeta:
    """Configuration that travels with a dataset.

    Attributes:
        shovel: the shovel that produced (or is to be modelled on) the data.
        material: the digging material.
        dt: nominal sampling interval (s), or None when cycles use different intervals.
            When set, every cycle's interval must equal it (relative tolerance 1e-4).
        noise: noise amplitude ``a`` as a fraction (0.10 means ±10 %, conventions §4), or None.
        seed: seed of the generator, or None for measured data.
        generator_version: name and version of the generator, or None for measured data.
        split: recorded train/test split, or None.
        extra: free-form JSON-compatible provenance (the simulator stores its settings here).
        foreign: top-level keys this format does not know, kept verbatim (JSON values) and
            written back; see `foreign_report`.
    """

    shovel: ShovelConfig
    material: MaterialConfig
    dt: float | None = None
    noise: float | None = None
    seed: int | None = None
    generator_version: str | None = None
    split: Split | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)
    foreign: Mapping[str, Any] = field(default_factory=dict)

    @property
    def foreign_keys(self) -> tuple[str, ...]:
        """The unknown top-level keys that were kept, sorted."""
        return tuple(sorted(self.foreign))

    def foreign_report(self) -> str | None:
        """One line naming the kept unknown keys (and a likely misspelling), or None."""
        if not self.foreign:
            return None
        parts = []
        for key in self.foreign_keys:
            close = difflib.get_close_matches(key, sorted(_KNOWN_KEYS), n=1, cutoff=0.7)
            parts.append(f"{key!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
        return (
            f"metadata '{META_KEY}' has key(s) this format does not know, kept unchanged and "
            f"not used by hpinn: {', '.join(parts)}"
        )

    def to_dict(self) -> dict[str, Any]:
        """The JSON object written under ``hpinn`` (full config objects, never names).

        Kept unknown keys (`foreign`) come first, so a known key always wins.
        """
        return {
            **{k: v for k, v in self.foreign.items() if k not in _KNOWN_KEYS},
            "format_version": FORMAT_VERSION,
            "shovel": self.shovel.to_dict(),
            "material": self.material.to_dict(),
            "dt": self.dt,
            "noise": self.noise,
            "seed": self.seed,
            "generator_version": self.generator_version,
            "split": None if self.split is None else self.split.to_dict(),
            "extra": dict(self.extra),
        }

    def to_json(self) -> str:
        """Canonical JSON (sorted keys, no whitespace): also the input of the fingerprint."""
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"), allow_nan=False)

    @classmethod
    def from_json(cls, text: str | bytes, *, source: str) -> DatasetMeta:
        """Parse and validate the metadata JSON; errors name ``source`` and the key."""
        try:
            obj = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DatasetError(
                f"{source}: metadata '{META_KEY}' is not valid JSON ({exc}); "
                "write it with hpinn.data.write_dataset or fix the JSON"
            ) from exc
        return cls.from_dict(obj, source=source)

    @classmethod
    def from_dict(cls, obj: object, *, source: str) -> DatasetMeta:
        """Validate a decoded metadata object; errors name ``source`` and the key."""
        if not isinstance(obj, Mapping):
            raise DatasetError(
                f"{source}: metadata '{META_KEY}' must be a JSON object, got {type(obj).__name__}"
            )
        foreign = {str(k): obj[k] for k in sorted(set(obj) - _KNOWN_KEYS)}
        version = obj.get("format_version", FORMAT_VERSION)
        if version != FORMAT_VERSION:
            raise DatasetError(
                f"{source}: metadata key '{META_KEY}.format_version' is {version!r}; "
                f"this version of hpinn reads format_version {FORMAT_VERSION}"
            )
        for key in ("shovel", "material"):
            if key not in obj or obj[key] is None:
                raise DatasetError(
                    f"{source}: metadata '{META_KEY}' has no '{key}'; give the full {key} "
                    "configuration object or the name of a shipped one"
                )
        shovel = _shovel(obj["shovel"], source)
        material = _material(obj["material"], source)
        dt = _optional_float(obj, "dt", source, positive=True)
        noise = _optional_float(obj, "noise", source, positive=False)
        if noise is not None and not 0.0 <= noise < 1.0:
            raise DatasetError(
                f"{source}: metadata key '{META_KEY}.noise' is {noise}; it is a fraction in "
                "[0, 1) (0.10 means ±10 %)"
            )
        seed = obj.get("seed")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
            raise DatasetError(
                f"{source}: metadata key '{META_KEY}.seed' must be an integer or null, got {seed!r}"
            )
        version_str = obj.get("generator_version")
        if version_str is not None and not isinstance(version_str, str):
            raise DatasetError(
                f"{source}: metadata key '{META_KEY}.generator_version' must be a string or "
                f"null, got {version_str!r}"
            )
        extra = obj.get("extra") or {}
        if not isinstance(extra, Mapping):
            raise DatasetError(
                f"{source}: metadata key '{META_KEY}.extra' must be a JSON object, "
                f"got {type(extra).__name__}"
            )
        return cls(
            shovel=shovel,
            material=material,
            dt=dt,
            noise=noise,
            seed=seed,
            generator_version=version_str,
            split=_split(obj.get("split"), source),
            extra=dict(extra),
            foreign=foreign,
        )


_C = TypeVar("_C", ShovelConfig, MaterialConfig)


def _shipped_or_inline(
    value: object,
    source: str,
    *,
    what: str,
    shipped: tuple[str, ...],
    load: Callable[[str], _C],
    from_dict: Callable[..., _C],
) -> _C:
    """The ``what`` (``"shovel"``/``"material"``) config of the metadata: a shipped name or
    the full config object, never a path.

    Only shipped names: metadata of an uploaded file must never make the loader read an
    arbitrary path from the server's disk.
    """
    key = f"{META_KEY}.{what}"
    if isinstance(value, str):
        if value not in shipped:
            raise DatasetError(
                f"{source}: unknown {what} {value!r} in metadata key '{key}'; give a shipped "
                f"name ({', '.join(shipped)}) or the full config object"
            )
        try:
            return load(value)
        except ConfigError as exc:
            raise DatasetError(f"{source}: metadata key '{key}': {exc}") from exc
    if isinstance(value, Mapping):
        try:
            return from_dict(dict(value), source=f"{source}: metadata '{key}'")
        except ConfigError as exc:
            raise DatasetError(str(exc)) from exc
    raise DatasetError(
        f"{source}: metadata key '{key}' must be a shipped name or a config object, "
        f"got {type(value).__name__}"
    )


def _shovel(value: object, source: str) -> ShovelConfig:
    return _shipped_or_inline(
        value, source, what="shovel", shipped=SHIPPED_SHOVELS, load=load_shovel,
        from_dict=ShovelConfig.from_dict,
    )  # fmt: skip


def _material(value: object, source: str) -> MaterialConfig:
    return _shipped_or_inline(
        value, source, what="material", shipped=SHIPPED_MATERIALS, load=load_material,
        from_dict=MaterialConfig.from_dict,
    )  # fmt: skip


def _optional_float(
    obj: Mapping[str, object], key: str, source: str, *, positive: bool
) -> float | None:
    value = obj.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DatasetError(
            f"{source}: metadata key '{META_KEY}.{key}' must be a finite number or null, "
            f"got {value!r}"
        )
    if positive and value <= 0:
        raise DatasetError(
            f"{source}: metadata key '{META_KEY}.{key}' must be > 0 (seconds), got {value!r}"
        )
    return float(value)


def _split(value: object, source: str) -> Split | None:
    if value is None:
        return None
    key = f"{META_KEY}.split"
    if not isinstance(value, Mapping) or set(value) != {"train", "test"}:
        raise DatasetError(
            f"{source}: metadata key '{key}' must be null or an object with exactly the keys "
            "'train' and 'test' (lists of cycle ids)"
        )
    parts: dict[str, tuple[str, ...]] = {}
    for name in ("train", "test"):
        ids = value[name]
        if not isinstance(ids, Sequence) or isinstance(ids, str):
            raise DatasetError(f"{source}: metadata key '{key}.{name}' must be a list of cycle ids")
        out: list[str] = []
        for item in ids:
            if isinstance(item, bool) or not isinstance(item, int | str):
                raise DatasetError(
                    f"{source}: metadata key '{key}.{name}' holds {item!r}; cycle ids are "
                    "integers or strings"
                )
            out.append(str(item))
        parts[name] = tuple(out)
    return Split(train=parts["train"], test=parts["test"])
