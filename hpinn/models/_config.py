"""The frozen model configurations' manifest round trip, written once (`DictConfig`).

A model config is a frozen dataclass that inherits `DictConfig` and names itself in
``config_name`` (used in error messages); it gets ``to_dict()`` (JSON-ready, tuples become
lists) and ``from_dict(data)`` (missing keys take the defaults, unknown keys raise
``ValueError`` naming the key and the class).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Self, TypeVar

__all__ = ["DictConfig", "config_from_dict", "config_to_dict"]

C = TypeVar("C")


def config_to_dict(config: object) -> dict[str, Any]:
    """Return a JSON-ready dict of a frozen config dataclass (tuples become lists)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"expected a config dataclass instance, got {type(config).__name__}")
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def config_from_dict(cls: type[C], data: dict[str, Any], *, what: str) -> C:
    """Build ``cls`` from ``data``; unknown keys raise ``ValueError`` naming key and class.

    Missing keys take the dataclass defaults, so manifests written by an older version with
    fewer options still load. Lists become tuples (JSON has no tuples).
    """
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    if not isinstance(data, dict):
        raise ValueError(f"{what} must be a JSON object (dict), got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(
            f"{what}: unknown key(s) {unknown} for {cls.__name__}; valid keys: {sorted(names)}"
        )
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what}: invalid {cls.__name__}: {exc}") from exc


class DictConfig:
    """Mixin of the model config dataclasses: ``to_dict`` / ``from_dict`` (the manifest's
    ``architecture``). Subclasses set ``config_name`` (e.g. ``"hpinn config"``)."""

    config_name: ClassVar[str] = "config"

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of the fields (tuples become lists)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        """Build the config from ``data``; unknown keys raise ``ValueError`` naming them."""
        return config_from_dict(cls, data, what=cls.config_name)
