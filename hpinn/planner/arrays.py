"""The planner's one array check: a finite 1-D float64 array, or an error naming the sample.

Shared by the candidates (:mod:`hpinn.planner.candidates`) and the pile profiles
(:mod:`hpinn.planner.surface`), which turn :class:`ArrayError` into their own errors (with the
candidate, or the ``pile.x[3]`` field). ``hpinn.inference`` keeps its private twin
(``_as_1d``, raising its ``InputError`` with the window index): sharing one would need it to
expose a public helper.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["ArrayError", "FloatArray", "finite_1d"]

FloatArray = npt.NDArray[np.float64]


class ArrayError(ValueError):
    """``field`` (``step`` its sample, or None for the whole array) is not a finite 1-D array
    of numbers; ``detail`` says what is wrong, without the field's name."""

    def __init__(self, field: str, detail: str, step: int | None = None) -> None:
        self.field = field
        self.step = step
        self.detail = detail
        self.where = field if step is None else f"{field}[{step}]"
        super().__init__(f"{self.where} {detail}")


def finite_1d(value: npt.ArrayLike, field: str) -> FloatArray:
    """``value`` as a float64 array, checked 1-D and finite.

    Raises:
        ArrayError: not numbers, not 1-D, or a NaN/±∞ (the first one's index in ``step``).
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ArrayError(field, f"must be an array of numbers ({exc})") from exc
    if arr.ndim != 1:
        raise ArrayError(field, f"must be a 1-D array, got shape {arr.shape}")
    if not np.isfinite(arr.sum()):  # fast path: a finite sum means every value is finite
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:  # (a sum of huge finite values may overflow: no bad value then)
            i = int(bad[0])
            raise ArrayError(field, f"is {arr[i]}; every value must be finite", step=i)
    return arr
