"""A shovel's case history: single windows typed like a file once the shovel has one
(issue 10 §2; docs/model.md "Latent intervals", item 7).

Per file, the latent intervals take a case type ("quiet" or "biased") from the file's
statistic Z, the residual fitted over blocks of `DEFAULT_BLOCK_WINDOWS` consecutive windows
(`hpinn.uncertainty.dataset_intervals`). A shovel that streams its cycles one window at a
time (a mine sending one window per request) has the same blocks, spread over its calls:
its earlier windows with measured motor forces. `CaseHistory` keeps, for one shovel, what
the block statistic needs from them — per window of the block in progress the residual
fit's sufficient statistics (`hpinn.uncertainty.ResidualStats`, 2 (K² + K + 2) numbers
whatever the window's length) and the latent Gram sums, and per completed block only its
Z_b² — so its memory is bounded (`CaseHistory.nbytes`): at most one block of window
statistics and the last ``max_blocks`` blocks' Z_b². Z is then `case_statistic` over the
blocks held, the block fit `fit_blocks` and `block_z2`: the per-file arithmetic, not a copy
of it; streaming a file window by window gives the per-file Z (to rounding) once the
history holds all of the file's blocks and the file is whole blocks long.

`shovel_intervals` is the single-window interval path with histories (``Predictor.predict(
..., histories=[...])``): each window with a history and measured forces is added to its
history first; a window whose history then holds at least one whole block gets, for every
latent the dataset calibration gates, its case type's interval (`typed_half`: that type's
floor, σ weight and q̂, σ from the dataset calibration's perturbations); the others (no
history, no forces, fewer than one block, an ungated latent) keep the per-window calibration
(`window_intervals`).

Differences from a file, and why:

* Blocks are exactly ``block_windows`` measured windows; a file's remainder joins its last
  block, a stream's waits for the next one (a stream has no end). A window without
  measured forces is not counted (a file's counts, and adds nothing to its block's fit).
* Z is the mean over the last ``max_blocks`` blocks (default `DEFAULT_HISTORY_BLOCKS` = 4,
  160 cycles: the calibration files' length, `CASE_MIN_BLOCKS`, so that Z rests on as many
  blocks as the gate was placed on, and a change of material is followed within 160
  cycles), not over the whole stream.
* From one to three blocks, Z rests on fewer blocks than the calibration's files (a single
  block of the wrong material fell under the gate in 1 of 48 blocks, a right one over it in
  1 of 120; docs/results.md); measured per streamed case in docs/results.md.
* A history holds one shovel and one material, consecutive whole cycles, like a file: the
  caller keys it (the API keeps one per model version and ``shovel_id``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
from torch import nn

from hpinn.physics.config import MaterialConfig
from hpinn.types import SequenceBatch
from hpinn.uncertainty import (
    CASE_MIN_BLOCKS,
    LATENTS,
    RESIDUAL_PRIOR,
    Calibration,
    CaseType,
    Interval,
    ResidualStats,
    _measured_grid,
    _padded_forces,
    _padded_grid,
    _perturbed_passes,
    _spread,
    block_z2,
    case_statistic,
    fit_blocks,
    latent_grams,
    latent_interval,
    residual_stats,
    typed_half,
    window_intervals,
)

__all__ = [
    "DEFAULT_HISTORY_BLOCKS",
    "CaseHistory",
    "ShovelIntervals",
    "shovel_intervals",
]

FloatArray = npt.NDArray[np.float64]

DEFAULT_HISTORY_BLOCKS = CASE_MIN_BLOCKS
"""Blocks whose Z_b² a `CaseHistory` keeps (the last ones): the calibration files' 4 blocks
(160 cycles at 40), on which the gate was placed."""


class CaseHistory:
    """The running case state of one shovel: its last blocks' Z_b² and the block in progress.

    Args:
        block_windows: measured windows per block (the dataset calibration's,
            `CaseHistory.for_calibration`).
        directions: K, the number of perturbations of the residual fit (the dataset
            calibration's); a window with another K is refused.
        max_blocks: completed blocks kept (the oldest is dropped first).
        prior: the residual fit's prior (`hpinn.uncertainty.RESIDUAL_PRIOR`).

    Raises:
        ValueError: ``block_windows`` < 1, ``max_blocks`` < 1 or ``directions`` < 0.
    """

    def __init__(
        self,
        block_windows: int,
        directions: int,
        *,
        max_blocks: int = DEFAULT_HISTORY_BLOCKS,
        prior: float = RESIDUAL_PRIOR,
    ) -> None:
        if block_windows < 1 or max_blocks < 1 or directions < 0:
            raise ValueError(
                f"a case history needs block_windows >= 1, max_blocks >= 1 and directions "
                f">= 0, got {block_windows}, {max_blocks}, {directions}"
            )
        self.block_windows = block_windows
        self.directions = directions
        self.max_blocks = max_blocks
        self.prior = prior
        k = directions
        self._xtx = np.zeros((block_windows, 2, k, k))
        self._xtr = np.zeros((block_windows, 2, k))
        self._rtr = np.zeros((block_windows, 2))
        self._count = np.ones((block_windows, 2))
        self._pending = 0
        self._grams: dict[str, FloatArray] = {}
        self._z2: deque[dict[str, float]] = deque(maxlen=max_blocks)
        self.windows = 0
        """Measured windows added so far (all of them, dropped blocks included)."""

    @classmethod
    def for_calibration(
        cls, calibration: Calibration, *, max_blocks: int = DEFAULT_HISTORY_BLOCKS
    ) -> CaseHistory:
        """A history for the windows of a checkpoint with this calibration (its dataset
        part's block size and perturbations).

        Raises:
            ValueError: the calibration has no dataset part with case types (nothing to type).
        """
        data = calibration.dataset
        if data is None or not data.gates:
            raise ValueError(
                "the calibration has no per-file case types (Calibration.dataset.gates): "
                "recalibrate with `hpinn calibrate` on files of at least 4 blocks"
            )
        return cls(data.block_windows, len(data.perturbations), max_blocks=max_blocks)

    @property
    def blocks(self) -> int:
        """Completed blocks held (at most ``max_blocks``)."""
        return len(self._z2)

    @property
    def pending(self) -> int:
        """Measured windows of the block in progress."""
        return self._pending

    @property
    def nbytes(self) -> int:
        """Bytes of the arrays held: fixed by ``block_windows``, K and ``max_blocks``."""
        arrays = (self._xtx, self._xtr, self._rtr, self._count, *self._grams.values())
        return int(sum(a.nbytes for a in arrays)) + 8 * len(self._grams) * self.max_blocks

    def add(self, stats: ResidualStats, grams: Mapping[str, FloatArray]) -> None:
        """Add windows, in order: their `ResidualStats` and `latent_grams` (B rows each). A
        window without a measured sample is skipped; each ``block_windows``-th measured one
        closes a block (its Z_b² kept, its window statistics dropped).

        Raises:
            ValueError: a window's K is not this history's, or the latents change.
        """
        k = stats.xtr.shape[2]
        if k != self.directions:
            raise ValueError(
                f"the window's residual fit has {k} directions, this history {self.directions}: "
                "a history belongs to one calibration"
            )
        if self._grams and set(grams) != set(self._grams):
            raise ValueError(
                f"latents {sorted(grams)} differ from the history's {sorted(self._grams)}"
            )
        for i in range(stats.xtr.shape[0]):
            if not bool(stats.measured[i]):
                continue
            j = self._pending
            self._xtx[j], self._xtr[j] = stats.xtx[i], stats.xtr[i]
            self._rtr[j], self._count[j] = stats.rtr[i], stats.samples[i]
            for name, g in grams.items():
                if name not in self._grams:
                    self._grams[name] = np.zeros((k, k))
                self._grams[name] += g[i]
            self._pending += 1
            self.windows += 1
            if self._pending == self.block_windows:
                self._close_block()

    def _close_block(self) -> None:
        n = self.block_windows
        block = ResidualStats(self._xtx, self._xtr, self._rtr, self._count,
                              np.ones(n, dtype=bool))  # fmt: skip
        alpha, cov = fit_blocks(block, np.zeros(n), prior=self.prior)
        self._z2.append(
            {
                name: float(block_z2(alpha[:1], cov[:1], gram[None])[0])
                for name, gram in self._grams.items()
            }
        )
        self._pending = 0
        self._grams = {name: np.zeros_like(g) for name, g in self._grams.items()}

    def z(self, name: str) -> float | None:
        """The shovel's case statistic Z of latent ``name``: `case_statistic` over the blocks
        held (the mean of their Z_b², square-rooted); None with no whole block yet."""
        values = [b[name] for b in self._z2 if name in b]
        if not values:
            return None
        n = len(values)
        return float(case_statistic(np.asarray(values), np.arange(n))[0])

    def case(self, name: str, calibration: Calibration) -> CaseType | None:
        """The case type of latent ``name`` under ``calibration``'s gates, or None (no whole
        block yet, or the latent is not gated)."""
        data = calibration.dataset
        z = self.z(name)
        if z is None or data is None or name not in data.gates:
            return None
        gate = float(data.gates[name])
        return CaseType("biased" if data.for_case(name, z) is data.biased else "quiet", z, gate)


class ShovelIntervals(NamedTuple):
    """`shovel_intervals`' result, one entry per window: its intervals (as
    `window_intervals`'), and the case type of each latent that got its type's interval
    (empty: the per-window calibration)."""

    intervals: list[dict[str, Interval]]
    case_types: list[dict[str, CaseType]]


def shovel_intervals(
    model: nn.Module,
    batch: SequenceBatch,
    predictions: Sequence[Any],
    calibration: Calibration,
    *,
    material: MaterialConfig | None = None,
    level: float | None = None,
    measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None] | None,
    histories: Sequence[CaseHistory | None],
) -> ShovelIntervals:
    """Per window, its intervals with its shovel's history (module docstring).

    Args:
        model, batch, predictions, calibration, material, level: as in `window_intervals`.
        measured: per window, its measured (hoist, crowd) forces (N; NaN: not measured) or
            None.
        histories: per window, its shovel's `CaseHistory` or None; windows of one shovel in
            the order they were recorded (each is added before it is typed). Updated in place.

    Raises:
        ValueError: ``histories`` or ``measured`` has not one entry per window, or as
            `window_intervals`.
    """
    b, t = batch.mask.shape
    if len(histories) != len(predictions):
        raise ValueError(f"histories has {len(histories)} entries for {len(predictions)} windows")
    data = calibration.dataset
    gated = [] if data is None or data.biased is None else [
        name for name in data.gates if data.scale(name).residual == 0.0
    ]  # fmt: skip
    forces = None
    if measured is not None and gated and any(h is not None for h in histories):
        forces = _measured_grid(measured, predictions, b, t)
    rows = [] if forces is None else [
        i for i, h in enumerate(histories)
        if h is not None and bool(np.isfinite(forces[i, : predictions[i].steps]).any())
    ]  # fmt: skip
    types: list[dict[str, CaseType]] = [{} for _ in predictions]
    typed: dict[int, dict[str, Interval]] = {}
    names = [] if not rows else [
        n for n in gated if all(getattr(predictions[i], n, None) is not None for i in rows)
    ]  # fmt: skip
    if names and data is not None and forces is not None:
        sub = batch.select(rows)
        nominal = {n: _padded_grid([getattr(predictions[i], n) for i in rows], t) for n in names}
        nominal_forces = _padded_forces([predictions[i] for i in rows], t)
        passes = _perturbed_passes(model, sub, data.perturbations, material)
        sigma = _spread(nominal, passes)
        mask = sub.mask.cpu().numpy()
        stats = residual_stats(forces[rows] - nominal_forces,
                               [p.forces - nominal_forces for p in passes], mask)  # fmt: skip
        grams = latent_grams({n: [p.latents[n] - y for p in passes] for n, y in nominal.items()},
                             mask, stats.measured)  # fmt: skip
        depth = sub.depth.double().cpu().numpy()
        lv = calibration.level if level is None else level
        for j, i in enumerate(rows):
            history = histories[i]
            assert history is not None
            history.add(stats.select([j]), {n: g[j : j + 1] for n, g in grams.items()})
            steps = predictions[i].steps
            for n in names:
                kind = history.case(n, calibration)
                if kind is None:
                    continue
                types[i][n] = kind
                half = typed_half(data, n, kind.z, sigma[n][j, :steps], level)
                iv = latent_interval(n, nominal[n][j, :steps], half, depth[j, :steps], lv)
                typed.setdefault(i, {})[n] = iv
    present = [{n for n in LATENTS if getattr(p, n, None) is not None} for p in predictions]
    rest = [i for i in range(len(predictions)) if set(typed.get(i, {})) != present[i]]
    out: list[dict[str, Interval]] = [dict(typed.get(i, {})) for i in range(len(predictions))]
    if rest:
        own = window_intervals(
            model, batch.select(rest), [predictions[i] for i in rest], calibration,
            material=material, level=level,
            measured=None if measured is None else [measured[i] for i in rest],
        )  # fmt: skip
        for i, found in zip(rest, own, strict=True):
            out[i] = {**found, **typed.get(i, {})}
    return ShovelIntervals(out, types)
