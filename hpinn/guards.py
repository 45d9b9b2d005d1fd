"""Guards: does a checkpoint fit the data it is applied to?

Two checks, each returning plain-text messages (empty list: nothing to say) and, in the
library, emitting a Python warning of a `GuardWarning` subclass that each caller can filter:

* **Configuration** (`configuration_differences`, `warn_configuration`): every checkpoint
  records the shovel and material it was trained for (manifest ``shovel`` / ``material``).
  When the data's (or the request's) configuration differs in any number, the learned parts
  (mass matrix, potential, F_n) describe another machine or material: the latent estimates
  may be wrong even where the motor forces still look right. Names and descriptions are not
  compared, only the numbers, with relative tolerance ``rtol``.
* **Physics consistency** (`consistency_check`): on a window with measured motor forces, the
  model's RMSE per motor channel is compared with its RMSE on its own validation cycles
  (manifest ``metrics.validation.{hoist,crowd}_rmse``). Above ``factor`` times that, the model
  explains the forces far worse than on the data it was validated on. The samples out of the
  pile (depth = 0, where the resistance vanishes and the motor forces are the rigid-body
  dynamics alone) are checked on their own, with at least ``min_out_of_pile`` of them: a
  large error there points at the masses and geometry, not at the soil.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

__all__ = [
    "CONSISTENCY_FACTOR",
    "ConfigurationMismatchWarning",
    "GuardWarning",
    "PhysicsConsistencyWarning",
    "configuration_differences",
    "consistency_check",
    "warn_configuration",
    "warn_consistency",
]

CONSISTENCY_FACTOR = 3.0
"""A window's RMSE above this many times the validation RMSE is reported."""

_IGNORED = frozenset({"name", "description"})


class GuardWarning(UserWarning):
    """Base of the guards' warnings."""


class ConfigurationMismatchWarning(GuardWarning):
    """The data's shovel or material differs from the checkpoint's training configuration."""


class PhysicsConsistencyWarning(GuardWarning):
    """The model explains a window's measured motor forces far worse than its validation data."""


class _HasToDict(Protocol):
    def to_dict(self) -> dict[str, Any]: ...


def _as_dict(value: Mapping[str, Any] | _HasToDict) -> dict[str, Any]:
    return dict(value) if isinstance(value, Mapping) else dict(value.to_dict())


def _numbers_differ(a: object, b: object, rtol: float) -> bool:
    if isinstance(a, int | float) and isinstance(b, int | float):
        fa, fb = float(a), float(b)
        return not math.isclose(fa, fb, rel_tol=rtol, abs_tol=1e-12)
    return a != b


def configuration_differences(
    trained_shovel: Mapping[str, Any] | _HasToDict | None,
    trained_material: Mapping[str, Any] | _HasToDict | None,
    shovel: Mapping[str, Any] | _HasToDict | None = None,
    material: Mapping[str, Any] | _HasToDict | None = None,
    *,
    rtol: float = 1e-6,
    believed_shovel: Mapping[str, Any] | _HasToDict | None = None,
    believed_material: Mapping[str, Any] | _HasToDict | None = None,
) -> list[str]:
    """Messages naming every number in which ``shovel``/``material`` differ from the trained.

    Each argument is a config object (``to_dict()``) or its file-key dict; a given dict may be
    partial (only its keys are compared). None skips that side. Keys present on one side
    only (e.g. an optional drive limit) are not reported. ``believed_shovel``: for a
    checkpoint trained on an identified shovel (``training.identification.believed_shovel``
    of its manifest), the shovel its training file gave; data with exactly that shovel is
    what the model was trained on, so its shovel is not reported. ``believed_material``
    likewise for a checkpoint trained on an identified material
    (``training.identification.believed_material``, ``hpinn train --identify-material``).
    """
    out: list[str] = []
    if (
        believed_shovel is not None
        and shovel is not None
        and not configuration_differences(believed_shovel, None, shovel, None, rtol=rtol)
    ):
        shovel = None  # fmt: skip
    if (
        believed_material is not None
        and material is not None
        and not configuration_differences(None, believed_material, None, material, rtol=rtol)
    ):
        material = None  # fmt: skip
    for what, trained, given in (("shovel", trained_shovel, shovel),
                                 ("material", trained_material, material)):  # fmt: skip
        if trained is None or given is None:
            continue
        t, g = _as_dict(trained), _as_dict(given)
        diffs = []
        for key in sorted(set(t) & set(g) - _IGNORED):
            if _numbers_differ(t[key], g[key], rtol):
                rel = ""
                if isinstance(t[key], int | float) and isinstance(g[key], int | float) and t[key]:
                    rel = f" ({(float(g[key]) / float(t[key]) - 1) * 100:+.1f} %)"
                diffs.append(f"{key} {g[key]!r} vs {t[key]!r}{rel}")
        if diffs:
            out.append(
                f"the data's {what} {g.get('name', '?')!r} differs from the {what} "
                f"{t.get('name', '?')!r} the model was trained for: {'; '.join(diffs)} "
                "(data vs checkpoint); the latent estimates (F_n, F_t, loaded mass) may be wrong "
                "even where the motor forces fit: train on this configuration"
            )
    return out


def warn_configuration(
    trained_shovel: Mapping[str, Any] | _HasToDict | None,
    trained_material: Mapping[str, Any] | _HasToDict | None,
    shovel: Mapping[str, Any] | _HasToDict | None = None,
    material: Mapping[str, Any] | _HasToDict | None = None,
    *,
    stacklevel: int = 2,
    believed_shovel: Mapping[str, Any] | _HasToDict | None = None,
    believed_material: Mapping[str, Any] | _HasToDict | None = None,
) -> list[str]:
    """`configuration_differences`, each emitted as a `ConfigurationMismatchWarning`."""
    messages = configuration_differences(
        trained_shovel, trained_material, shovel, material, believed_shovel=believed_shovel,
        believed_material=believed_material,
    )  # fmt: skip
    for message in messages:
        warnings.warn(message, ConfigurationMismatchWarning, stacklevel=stacklevel + 1)
    return messages


def consistency_check(
    predicted: npt.ArrayLike,
    measured: npt.ArrayLike,
    depth: npt.ArrayLike,
    validation: Mapping[str, Any] | None,
    *,
    factor: float = CONSISTENCY_FACTOR,
    min_out_of_pile: int = 5,
) -> list[str]:
    """Messages where a window's motor forces are explained far worse than on validation.

    Args:
        predicted: ``(T, 2)`` predicted [hoist, crowd] (N).
        measured: ``(T, 2)`` measured [hoist, crowd] (N); NaN entries are skipped.
        depth: ``(T,)`` depth of the teeth (m); 0 marks samples out of the pile.
        validation: the manifest's ``metrics["validation"]`` (``hoist_rmse``, ``crowd_rmse``
            in N); None or missing figures: nothing is checked.
        factor: the ratio to the validation RMSE above which a message is returned.
        min_out_of_pile: fewest out-of-pile samples for their own check.
    """
    if not validation:
        return []
    pred = np.asarray(predicted, dtype=np.float64).reshape(-1, 2)
    meas = np.asarray(measured, dtype=np.float64).reshape(-1, 2)
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    out: list[str] = []
    for j, name in enumerate(("hoist", "crowd")):
        ref = validation.get(f"{name}_rmse")
        if not isinstance(ref, int | float) or not math.isfinite(ref) or ref <= 0:
            continue
        ok = np.isfinite(meas[:, j])
        for label, sel in (("", ok), (" out of the pile", ok & (d <= 0))):
            n = int(sel.sum())
            if n == 0 or (label and n < min_out_of_pile):
                continue
            rmse = float(np.sqrt(np.mean((pred[sel, j] - meas[sel, j]) ** 2)))
            if rmse > factor * ref:
                hint = (" (no digging resistance there: the rigid-body dynamics, i.e. the "
                        "shovel's masses and geometry, do not fit)" if label else "")  # fmt: skip
                out.append(
                    f"{name} force{label}: RMSE {rmse:.4g} N over {n} samples is "
                    f"{rmse / ref:.1f}x the model's validation RMSE ({ref:.4g} N){hint}; "
                    "the model does not explain this window's motor forces, so its latent "
                    "estimates are not to be trusted here"
                )
    return out


def warn_consistency(messages: list[str], *, stacklevel: int = 2) -> list[str]:
    """Emit each message as a `PhysicsConsistencyWarning`; returns ``messages``."""
    for message in messages:
        warnings.warn(message, PhysicsConsistencyWarning, stacklevel=stacklevel + 1)
    return messages
