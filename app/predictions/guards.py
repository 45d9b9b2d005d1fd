"""Configuration guards of a prediction request (`hpinn.guards`, issue 10 §3).

A model describes the shovel and material it was trained for (its manifest's ``shovel`` and
``material``). A request may say which shovel its data comes from (``shovel``: a shipped name
or the numbers of a :class:`~app.predictions.schemas.ShovelDescription`) and which material
is dug (``material`` overrides, which the McKyes F_t then uses). Every number that differs from
the model's becomes a warning of the run: the learned parts (mass matrix, potential, F_n) then
describe another machine or material, so the latent estimates may be wrong even where the
motor forces fit. The prediction itself still uses the model's shovel.
"""

from __future__ import annotations

import functools
from typing import Any

from app.core.errors import InvalidInput
from app.predictions.schemas import MaterialOverrides, ShovelDescription
from hpinn.guards import configuration_differences
from hpinn.physics.config import SHIPPED_SHOVELS, ConfigError, load_shovel

__all__ = ["configuration_warnings"]


def _shovel_numbers(shovel: str | ShovelDescription) -> dict[str, Any]:
    if isinstance(shovel, ShovelDescription):
        return shovel.model_dump(exclude_none=True)
    if shovel not in SHIPPED_SHOVELS:  # shipped names only: never a path on the server
        raise InvalidInput(
            "shovel",
            f"unknown shovel {shovel!r}: name a shipped shovel ({', '.join(SHIPPED_SHOVELS)}) "
            "or send its numbers (handle_mass, dipper_mass, sheave_x, ... in SI units)",
        )
    return dict(_shipped_shovel(shovel))


@functools.cache
def _shipped_shovel(name: str) -> dict[str, Any]:
    """A shipped shovel's file keys, read once per process (not on every request)."""
    try:
        return load_shovel(name).to_dict()
    except ConfigError as exc:  # pragma: no cover - the shipped files are tested
        raise InvalidInput("shovel", str(exc)) from exc


def configuration_warnings(
    manifest: dict[str, Any],
    shovel: str | ShovelDescription | None,
    material: MaterialOverrides | None,
) -> list[str]:
    """Messages naming every number of the request's shovel and material that differs from
    the model's (relative tolerance 1e-6); empty when the request names neither. A model
    trained on an identified shovel (``hpinn train --identify``) takes the shovel its training
    file believed as its own: a request naming that one is not warned; likewise the material
    of a model trained on an identified material (``--identify-material``).

    Raises:
        InvalidInput: (``shovel``) a name that is not a shipped shovel.
    """
    given_shovel = _shovel_numbers(shovel) if shovel is not None else None
    given_material = material.model_dump(exclude_none=True) if material is not None else None
    identification = (manifest.get("training") or {}).get("identification") or {}
    messages = configuration_differences(
        manifest.get("shovel"),
        manifest.get("material"),
        given_shovel,
        given_material or None,
        believed_shovel=identification.get("believed_shovel"),
        believed_material=identification.get("believed_material"),
    )
    return [m.replace("the data's", "the request's", 1) for m in messages]
