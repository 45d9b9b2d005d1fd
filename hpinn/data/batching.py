"""Batching: sequences padded to one masked `SequenceBatch`, and missing derivatives completed.

Both dataset files (`hpinn.data.Dataset.to_batch`, `Dataset.from_frame`) and prediction
windows (`hpinn.inference.Predictor.predict`, the service, the planner) go through these two
functions, so a cycle is batched and differentiated the same way wherever it comes from:

* `complete_derivatives` fills in ``psi_dot, r_dot, psi_ddot, r_ddot`` that a sequence lacks
  from its ``psi`` and ``r`` with the library's differentiator
  (`hpinn.physics.differentiate.differentiate`: central differences, one-sided ends,
  conventions §4), one batched call per (length, Δt, order) group of ψ and r series.
* `padded_batch` stacks variable-length sequences stored one after the other in flat columns
  into a ``(B, T)`` batch: each sequence is padded at the end by repeating its last sample
  (zero velocity there would be another motion, and physics evaluated on the padding stays
  finite) and ``mask`` is True on its real samples only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Final

import numpy as np
import torch
from numpy.typing import NDArray

from hpinn.data import columns as cols
from hpinn.physics.differentiate import differentiate
from hpinn.types import SequenceBatch

__all__ = ["BATCH_COLUMNS", "complete_derivatives", "pad_index", "padded_batch"]

FloatArray = NDArray[np.float64]

#: The columns a `SequenceBatch` needs: q, q̇, q̈ and the depth.
BATCH_COLUMNS: Final = ("psi", "r", *cols.DERIVATIVE_COLUMNS, "depth")


def complete_derivatives(
    arrays: Sequence[Mapping[str, FloatArray]],
    dts: Sequence[float],
    *,
    smooth_window: int | None = None,
) -> list[dict[str, FloatArray]]:
    """Each sequence's arrays with the derivatives it lacks filled in.

    ``psi_dot``, ``r_dot``, ``psi_ddot`` and ``r_ddot`` that a sequence does not carry are
    computed from its ``psi`` and ``r`` by the library's central differences
    (:func:`hpinn.physics.differentiate.differentiate`, conventions §4), with one batched call
    per (length, Δt, order) group: ψ and r of every sequence of that length and Δt together.
    Given arrays are returned unchanged.

    Args:
        arrays: per sequence, the 1-D float64 arrays by name (at least ``psi`` and ``r``).
        dts: per sequence, the sampling interval Δt (s).
        smooth_window: the differentiator's Savitzky–Golay window for the computed
            derivatives (None: plain finite differences).
    """
    done: list[dict[str, FloatArray]] = [dict(a) for a in arrays]
    # one group per (length, Δt, order): the (sequence, column) pairs lacking that derivative
    groups: dict[tuple[int, float, int], list[tuple[int, str, str]]] = {}
    for i, (a, dt) in enumerate(zip(arrays, dts, strict=True)):
        for target in cols.DERIVATIVE_COLUMNS:
            if target not in a:
                source, order = cols.DERIVATIVE_SOURCES[target]
                groups.setdefault((len(a["psi"]), dt, order), []).append((i, source, target))
    for (_, dt, order), members in groups.items():
        x = torch.from_numpy(np.stack([arrays[i][source] for i, source, _ in members]))
        with torch.no_grad():  # arrays in and out: no graph (short series then run in NumPy)
            d = differentiate(x, dt, dim=-1, order=order, smooth_window=smooth_window).numpy()
        for row, (i, _, target) in enumerate(members):
            done[i][target] = np.ascontiguousarray(d[row], dtype=np.float64)
    return done


def pad_index(
    starts: NDArray[np.int64], lengths: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """The ``(B, T)`` source rows and mask of sequences padded to the longest one.

    Sequence ``b`` occupies rows ``starts[b] .. starts[b] + lengths[b] - 1`` of flat columns;
    ``T = max(lengths)`` (0 for no sequence). Its padding repeats its last row.

    Returns:
        ``index`` (row of the flat column for every (b, t)) and ``mask`` (True where
        ``t < lengths[b]``).
    """
    steps = int(lengths.max()) if len(lengths) else 0
    step = np.arange(steps)[None, :]
    index = starts[:, None] + np.minimum(step, lengths[:, None] - 1)
    return index, step < lengths[:, None]


def padded_batch(
    columns: Mapping[str, FloatArray],
    starts: NDArray[np.int64],
    lengths: NDArray[np.int64],
    dts: FloatArray,
    *,
    dtype: torch.dtype = torch.float32,
    cycle_ids: tuple[str, ...] = (),
) -> SequenceBatch:
    """Stack sequences stored in flat columns into one padded, masked `SequenceBatch`.

    Args:
        columns: flat float64 columns by name (`hpinn.data.columns` names), sequences one
            after the other; they must hold `BATCH_COLUMNS`. Motor forces, latent truths
            (each) and clean forces are included when their columns are present.
        starts: ``(B,)`` first row of each sequence.
        lengths: ``(B,)`` number of rows of each sequence (≥ 1).
        dts: ``(B,)`` sampling interval of each sequence (s).
        dtype: floating dtype of the tensors.
        cycle_ids: the sequences' ids, for reports (may be empty).
    """
    if not dtype.is_floating_point:
        raise ValueError(f"padded_batch: dtype must be a floating dtype, got {dtype}")
    index, mask = pad_index(starts, lengths)

    def channel(name: str) -> torch.Tensor:
        return torch.from_numpy(columns[name][index]).to(dtype)

    def pair(a: str, c: str) -> torch.Tensor:
        return torch.stack([channel(a), channel(c)], dim=-1)  # (B, T, 2)

    def optional(name: str) -> torch.Tensor | None:
        return channel(name) if name in columns else None

    def optional_pair(names: tuple[str, str]) -> torch.Tensor | None:
        return pair(*names) if all(c in columns for c in names) else None

    return SequenceBatch(
        q=pair("psi", "r"),
        qd=pair("psi_dot", "r_dot"),
        qdd=pair("psi_ddot", "r_ddot"),
        depth=channel("depth"),
        dt=torch.from_numpy(np.asarray(dts, dtype=np.float64)).to(dtype),
        mask=torch.from_numpy(mask),
        motor_forces=optional_pair(cols.FORCE_COLUMNS),
        tangential_resistance=optional("tangential_resistance"),
        normal_resistance=optional("normal_resistance"),
        loaded_mass=optional("loaded_mass"),
        clean_motor_forces=optional_pair(cols.CLEAN_FORCE_COLUMNS),
        cycle_ids=cycle_ids,
    )
