"""Inference: a checkpoint -> load predictions for windows of a dig cycle.

One module (over 400 lines): the window records, their validation and `Predictor` are the
service's one entry point into the models; most of its length is their documentation.

`Predictor` wraps a model loaded by `hpinn.checkpoint.load_checkpoint`. Windows of any
lengths (≥ 3 samples) and sampling intervals are validated, their missing derivatives are
computed and all windows go through **one** forward pass: they are padded at the end to the
longest window and described by a mask, so the model is called once per `Predictor.predict`
call, whatever the number of windows. Derivatives and padding are those of dataset files
(`hpinn.data.batching`: `complete_derivatives`, central differences; `padded_batch`, the
last sample repeated).

Windows that do not start at the start of the dig cycle
--------------------------------------------------------
The sequence models (``hpinn`` and ``lstm``) carry the digging history in an LSTM state
that starts empty at the first sample *of the window*. A window cut from the middle of a
cycle is therefore predicted as if the dipper had started digging at the window's first
sample: the history-dependent parts (the loaded mass inside the learned mass matrix H and
potential V, and the history term of F_n) only know the samples inside the window. The
loaded mass before the window is unknown to the model and is effectively taken as the
history the window itself implies. Expect the first samples of such a window, and the
latent estimates (``loaded_mass``, ``normal_resistance``) throughout, to be less accurate
than for a window that starts at the start of the cycle; send whole cycles (or windows
from the cycle's start) when accuracy matters. The ``analytical`` model's swept-volume
loaded mass likewise integrates only over the window. See docs/results.md.

Guards (`hpinn.guards`)
-----------------------
`Predictor.configuration_warnings` compares the shovel and material the checkpoint was
trained for with the data's and warns (`hpinn.guards.ConfigurationMismatchWarning`);
``predict(..., shovel=...)`` does it for the shovel. `Predictor.consistency_warnings` checks
windows with measured motor forces against the model's validation RMSE
(`hpinn.guards.PhysicsConsistencyWarning`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from hpinn.case_history import CaseHistory, shovel_intervals
from hpinn.checkpoint import LoadedCheckpoint, Manifest, load_checkpoint
from hpinn.data.batching import BATCH_COLUMNS, complete_derivatives, pad_index
from hpinn.data.columns import DERIVATIVE_COLUMNS
from hpinn.names import OUTPUT_NAMES
from hpinn.types import LoadPrediction, SequenceBatch
from hpinn.uncertainty import (
    Calibration,
    CaseType,
    Interval,
    calibration_of,
    file_intervals,
    window_intervals,
)

__all__ = [
    "MIN_WINDOW_STEPS",
    "InputError",
    "Predictor",
    "WindowInput",
    "WindowPrediction",
    "complete_derivatives",
    "model_forward",
]

MIN_WINDOW_STEPS = 3
"""Fewest samples in a window: the central-difference derivatives need three."""

FloatArray = npt.NDArray[np.float64]

_REQUIRED = ("psi", "r", "depth")
_DERIVATIVES = DERIVATIVE_COLUMNS


class InputError(ValueError):
    """A window is unusable. ``window``, ``field`` and ``index`` say where.

    Attributes:
        window: index of the window in the list given to `Predictor.predict`.
        field: the offending field (``"psi"``, ``"dt"``, ...).
        index: the offending sample index within the field, or None for the whole field.
    """

    def __init__(self, message: str, *, window: int, field: str, index: int | None = None):
        super().__init__(message)
        self.window = window
        self.field = field
        self.index = index


@dataclass(frozen=True)
class WindowInput:
    """Contiguous samples of one dig cycle, uniformly sampled, in SI units.

    Attributes:
        psi: handle angle ψ from the downward vertical (rad), shape ``(T,)``.
        r: handle extension r (m), ``(T,)``.
        depth: depth of the teeth below the pile surface (m, ≥ 0), ``(T,)``.
        dt: sampling interval (s, > 0).
        psi_dot, r_dot, psi_ddot, r_ddot: optional derivatives (rad/s, m/s, rad/s², m/s²),
            ``(T,)`` each; the missing ones are computed from ψ and r by central differences.
    """

    psi: npt.ArrayLike
    r: npt.ArrayLike
    depth: npt.ArrayLike
    dt: float
    psi_dot: npt.ArrayLike | None = None
    r_dot: npt.ArrayLike | None = None
    psi_ddot: npt.ArrayLike | None = None
    r_ddot: npt.ArrayLike | None = None


@dataclass(frozen=True)
class WindowPrediction:
    """Predicted loads for one window, one value per input sample (SI units).

    Attributes:
        hoist_force: hoist-rope tension (N).
        crowd_force: crowd force along the handle (N).
        tangential_resistance: F_t (N), or None for a model without it (``lstm``).
        normal_resistance: F_n (N), or None.
        kinetic_energy: T (J), or None.
        potential_energy: V (J, model's own reference), or None.
        loaded_mass: m_t (kg), or None.
        intervals: latent name -> calibrated `hpinn.uncertainty.Interval` (lower, upper
            arrays), for the latents the model estimates; None when not asked for
            (``predict(..., intervals=True)``) or the checkpoint is not calibrated.
        case_types: latent name -> the `hpinn.uncertainty.CaseType` whose interval the
            latent got from its shovel's history (``predict(..., histories=...)``,
            `hpinn.case_history`); None where every interval is the per-window one.
    """

    hoist_force: FloatArray
    crowd_force: FloatArray
    tangential_resistance: FloatArray | None = None
    normal_resistance: FloatArray | None = None
    kinetic_energy: FloatArray | None = None
    potential_energy: FloatArray | None = None
    loaded_mass: FloatArray | None = None
    intervals: dict[str, Interval] | None = None
    case_types: dict[str, CaseType] | None = None

    @property
    def steps(self) -> int:
        return int(self.hoist_force.shape[0])

    def to_dict(self) -> dict[str, list[float] | None]:
        """JSON-ready dict: field -> list of floats (None where not estimated)."""
        out: dict[str, list[float] | None] = {}
        for name in _OUTPUTS:
            value = getattr(self, name)
            out[name] = None if value is None else value.tolist()
        return out


_OUTPUTS = OUTPUT_NAMES


@dataclass(frozen=True)
class _Window:
    """A validated window: float64 arrays, derivatives possibly still missing."""

    arrays: dict[str, FloatArray]
    dt: float
    steps: int


def _as_1d(value: npt.ArrayLike, *, window: int, field: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: an int > 1.8e308
        raise InputError(
            f"window {window}: {field} must be an array of numbers ({exc})",
            window=window,
            field=field,
        ) from exc
    if arr.ndim != 1:
        raise InputError(
            f"window {window}: {field} must be 1-D, got shape {arr.shape}",
            window=window,
            field=field,
        )
    total = arr.sum()  # under _validate's np.errstate: an overflow is reported below
    if np.isfinite(total):  # fast path: a finite sum means every value is finite
        return arr
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise InputError(
            f"window {window}: {field}[{i}] is {arr[i]}; every value must be finite",
            window=window,
            field=field,
            index=i,
        )
    # Every value is finite but their sum overflows float64: values no SI quantity here has.
    i = int(np.argmax(np.abs(arr)))
    raise InputError(
        f"window {window}: {field}[{i}] is {arr[i]:.3g}, too large: the values of {field} "
        f"overflow float64 when added; give {field} in SI units",
        window=window,
        field=field,
        index=i,
    )


def _validate(w: WindowInput, window: int) -> _Window:
    """Check one window; raises `InputError` naming the field and sample index."""
    if not isinstance(w.dt, int | float) or not math.isfinite(w.dt) or w.dt <= 0:
        raise InputError(
            f"window {window}: dt must be a finite number of seconds > 0, got {w.dt!r}",
            window=window,
            field="dt",
        )
    arrays: dict[str, FloatArray] = {}
    with np.errstate(over="ignore", invalid="ignore"):  # once for the seven sums of _as_1d
        for name in _REQUIRED + _DERIVATIVES:
            value = getattr(w, name)
            if value is None:
                continue
            arrays[name] = _as_1d(value, window=window, field=name)
    steps = arrays["psi"].shape[0]
    for name, arr in arrays.items():
        if arr.shape[0] != steps:
            raise InputError(
                f"window {window}: {name} has {arr.shape[0]} samples but psi has {steps}; "
                "every array of a window must have the same length",
                window=window,
                field=name,
            )
    if steps < MIN_WINDOW_STEPS:
        raise InputError(
            f"window {window}: psi has {steps} samples; a window needs at least "
            f"{MIN_WINDOW_STEPS} (central differences)",
            window=window,
            field="psi",
        )
    if arrays["depth"].min() < 0:
        i = int(np.flatnonzero(arrays["depth"] < 0)[0])
        raise InputError(
            f"window {window}: depth[{i}] = {arrays['depth'][i]} m is negative; depth is the "
            "depth of the teeth below the pile surface, 0 out of the pile",
            window=window,
            field="depth",
            index=i,
        )
    return _Window(arrays=arrays, dt=float(w.dt), steps=steps)


def _make_batch(windows: Sequence[_Window], dtype: torch.dtype) -> SequenceBatch:
    """Pad the validated windows, derivatives completed, into one `SequenceBatch` (mask on
    real samples), as dataset cycles are (`hpinn.data.batching`)."""
    full = complete_derivatives([w.arrays for w in windows], [w.dt for w in windows])
    lengths = np.array([w.steps for w in windows], dtype=np.int64)
    dts = np.array([w.dt for w in windows], dtype=np.float64)
    # `padded_batch`'s padding and conversion, on all seven columns at once: (B, T, 7) in
    # BATCH_COLUMNS order [ψ, r, ψ̇, ṙ, ψ̈, r̈, d], one conversion, the fields views of it
    if bool((lengths == lengths[0]).all()):  # one length (a single window): nothing to pad
        stacked = np.stack([np.stack([a[name] for name in BATCH_COLUMNS], -1) for a in full])
        data = torch.from_numpy(stacked).to(dtype)
        mask = np.ones(stacked.shape[:2], dtype=np.bool_)
    else:
        starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        flat = np.stack([np.concatenate([a[name] for a in full]) for name in BATCH_COLUMNS], -1)
        index, mask = pad_index(starts, lengths)
        data = torch.from_numpy(flat[index]).to(dtype)
    return SequenceBatch(
        q=data[..., 0:2],
        qd=data[..., 2:4],
        qdd=data[..., 4:6],
        depth=data[..., 6],
        dt=torch.from_numpy(dts).to(dtype),
        mask=torch.from_numpy(mask),
    )


def model_forward(model: nn.Module, batch: SequenceBatch, material: Any = None) -> LoadPrediction:
    """One forward pass under ``torch.inference_mode`` (no graph, no version counters).

    Every model computes its derivatives ∂H/∂q, ∂V/∂q in forward mode inside the network
    (``hpinn.models._nets``), so none needs autograd at inference.

    Args:
        model: the model (``forward(batch, material) -> LoadPrediction``).
        batch: the input batch.
        material: optional material override passed to the model.
    """
    with torch.inference_mode():
        out: LoadPrediction = model(batch, material)
        return out


def _model_dtype(model: nn.Module) -> torch.dtype:
    for p in model.parameters():
        return p.dtype
    for buf in model.buffers():
        if buf.is_floating_point():
            return buf.dtype
    return torch.float32


class Predictor:
    """Predicts hoist/crowd forces and latent loads for windows with one loaded model.

    Create it with `Predictor.from_checkpoint`. Thread-compatible for reading (the model is
    in eval mode and not modified), but one `predict` call at a time per instance is the
    simplest contract for a server (torch already parallelises a call).

    Attributes:
        manifest: the checkpoint's validated manifest.
        model: the loaded model (eval mode).
        kind: the model kind.
        path: the checkpoint directory, or None when built from a model in memory.
    """

    def __init__(self, model: nn.Module, manifest: Manifest, *, path: Path | None = None) -> None:
        self.model = model.eval()
        self.manifest = manifest
        self.kind = manifest.kind
        self.path = path
        self._dtype = _model_dtype(model)
        self.calibration: Calibration | None = calibration_of(manifest)
        """The manifest's latent-interval calibration (`hpinn.uncertainty`), or None."""

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike[str], *, threads: int | None = None
    ) -> Predictor:
        """Load and verify the checkpoint at ``path`` (sha256 checked) and wrap it.

        Args:
            path: checkpoint directory.
            threads: if given, ``torch.set_num_threads(threads)`` (process-wide).
        """
        if threads is not None:
            torch.set_num_threads(threads)
        loaded: LoadedCheckpoint = load_checkpoint(path)
        return cls(loaded.model, loaded.manifest, path=loaded.path)

    def warmup(self, steps: int = 120, windows: int = 2) -> None:
        """Run a forward pass on synthetic windows so that the first real call is fast.

        The windows are plausible for the checkpoint's shovel (handle extension from its
        ``handle_length``), but any finite input would do.
        """
        length = float(self.manifest.shovel.get("handle_length", 1.0))
        t = np.linspace(0.0, 1.0, steps)
        w = WindowInput(
            psi=0.3 + 0.5 * t,
            r=length * (0.6 + 0.2 * t),
            depth=np.maximum(0.0, np.sin(np.pi * t)) * 0.1 * length,
            dt=0.1,
        )
        self.predict([w] * windows)

    def configuration_warnings(
        self, shovel: Any = None, material: Any = None, *, warn: bool = True
    ) -> list[str]:
        """Where ``shovel`` / ``material`` (configs or file-key dicts) differ from the training.

        Args:
            shovel, material: the data's configuration; None skips that side.
            warn: also emit each message as a `hpinn.guards.ConfigurationMismatchWarning`.
        """
        from hpinn.guards import configuration_differences, warn_configuration

        record = self.manifest.training.get("identification") or {}
        believed, believed_m = record.get("believed_shovel"), record.get("believed_material")
        if warn:
            return warn_configuration(self.manifest.shovel, self.manifest.material, shovel,
                                      material, stacklevel=2, believed_shovel=believed,
                                      believed_material=believed_m)  # fmt: skip
        return configuration_differences(
            self.manifest.shovel, self.manifest.material, shovel, material,
            believed_shovel=believed, believed_material=believed_m,
        )  # fmt: skip

    def consistency_warnings(
        self,
        windows: Sequence[WindowInput],
        predictions: Sequence[WindowPrediction],
        measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None],
        *,
        warn: bool = True,
    ) -> list[list[str]]:
        """Per window, `hpinn.guards.consistency_check` of the measured (hoist, crowd) forces
        (None: not measured, nothing checked) against the manifest's validation RMSE.

        Args:
            windows, predictions: the inputs and outputs of one `predict` call.
            measured: per window, (hoist, crowd) arrays (N) or None.
            warn: also emit each message as a `hpinn.guards.PhysicsConsistencyWarning`.
        """
        from hpinn.guards import consistency_check, warn_consistency

        validation = self.manifest.metrics.get("validation")
        out: list[list[str]] = []
        for i, (w, p, m) in enumerate(zip(windows, predictions, measured, strict=True)):
            if m is None:
                out.append([])
                continue
            pred = np.stack([p.hoist_force, p.crowd_force], axis=-1)
            meas = np.stack([np.asarray(m[0], float), np.asarray(m[1], float)], axis=-1)
            found = consistency_check(pred, meas, np.asarray(w.depth, float), validation)
            msgs = [f"window {i}: {text}" for text in found]
            if warn:
                warn_consistency(msgs, stacklevel=2)
            out.append(msgs)
        return out

    def predict(
        self,
        windows: Sequence[WindowInput],
        material: Any = None,
        *,
        shovel: Any = None,
        intervals: bool = False,
        measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None] | None = None,
        one_shovel: bool = False,
        histories: Sequence[CaseHistory | None] | None = None,
    ) -> list[WindowPrediction]:
        """Predict every window in one vectorised forward pass.

        Args:
            windows: the windows (any lengths ≥ 3, any dt); see the module docstring for
                windows that do not start at the dig cycle's start.
            material: optional ``MaterialConfig`` overriding the checkpoint's material in
                the McKyes tangential resistance (models without physics ignore it).
            shovel: optional shovel the windows come from (config or file-key dict); where
                it differs from the checkpoint's, a `hpinn.guards.ConfigurationMismatchWarning`
                is emitted (the model still predicts with its own shovel).
            intervals: also compute the calibrated latent intervals
                (`predict_intervals`; K extra forward passes).
            measured: per window, its measured (hoist, crowd) forces (N) or None; with
                ``intervals``, they widen the intervals where the model explains them worse
                (`predict_intervals`).
            one_shovel: with ``intervals`` and ``measured``: the windows are consecutive
                whole dig cycles of one shovel and material, like a file; then the per-file
                calibration applies (`predict_intervals`).
            histories: with ``intervals``: per window, its shovel's
                `hpinn.case_history.CaseHistory` (or None); see `predict_intervals`.

        Returns:
            One `WindowPrediction` per window, each as long as its window.

        Raises:
            InputError: a non-finite value (or values whose sum overflows float64), arrays
                of different lengths, fewer than 3 samples, a bad dt or a negative depth,
                naming window, field and index.
        """
        if shovel is not None:
            self.configuration_warnings(shovel, None)
        if len(windows) == 0:
            return []
        valid = [_validate(w, i) for i, w in enumerate(windows)]
        batch = _make_batch(valid, self._dtype)
        pred = model_forward(self.model, batch, material)
        present = [name for name in _OUTPUTS if getattr(pred, name) is not None]
        stacked = torch.stack([getattr(pred, name) for name in present]).double().numpy()
        arrays: dict[str, FloatArray | None] = dict.fromkeys(_OUTPUTS)
        arrays.update(zip(present, stacked, strict=True))  # (B, T) views, one conversion
        out: list[WindowPrediction] = []
        for i, w in enumerate(valid):

            def cut(name: str, row: int = i, n: int = w.steps) -> FloatArray | None:
                a = arrays[name]
                return None if a is None else a[row, :n].copy()

            hoist, crowd = cut("hoist_force"), cut("crowd_force")
            assert hoist is not None and crowd is not None  # LoadPrediction requires them
            out.append(
                WindowPrediction(
                    hoist_force=hoist,
                    crowd_force=crowd,
                    tangential_resistance=cut("tangential_resistance"),
                    normal_resistance=cut("normal_resistance"),
                    kinetic_energy=cut("kinetic_energy"),
                    potential_energy=cut("potential_energy"),
                    loaded_mass=cut("loaded_mass"),
                )
            )
        if intervals:
            return self._with_intervals(batch, out, material, measured, one_shovel, histories)
        return out

    def predict_intervals(
        self,
        windows: Sequence[WindowInput],
        predictions: Sequence[WindowPrediction],
        material: Any = None,
        *,
        measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None] | None = None,
        one_shovel: bool = False,
        histories: Sequence[CaseHistory | None] | None = None,
    ) -> list[WindowPrediction]:
        """``predictions`` (of ``predict(windows, material)``) with their latent intervals.

        The intervals are the checkpoint's calibration (`hpinn.uncertainty`, the manifest's
        ``"uncertainty"``): one forward pass per perturbed configuration, the nominal
        predictions are not recomputed. Unchanged predictions when the checkpoint is not
        calibrated or the model has no latents.

        Args:
            measured: per window, its measured (hoist, crowd) forces (N; NaN where a sample
                is not measured) or None. Given, and the calibration has a residual term,
                a window's intervals follow the latent shift its motor-force residual
                points at (`hpinn.uncertainty.residual_sensitivity`): they widen where the
                model explains the measured forces worse. Without, the calibration's
                ``unmeasured`` intervals.
            one_shovel: declare that the windows are consecutive whole dig cycles of one
                shovel and one material, as the cycles of a file are. Then, with
                ``measured`` and a calibration with a per-file part
                (`hpinn.uncertainty.Calibration.dataset`), the intervals are the per-file
                ones (`hpinn.uncertainty.dataset_intervals`: the residual fitted over
                blocks of its ``block_windows`` windows, the case type from all of them),
                what ``hpinn predict`` gives on a file; with fewer windows than one block,
                the per-window ones. Not the default: a window's interval then depends on
                the other windows of the call, and covers at the calibrated level only
                when they are like the calibration files' cycles (one shovel, one
                material, whole cycles in order); a call that mixes shovels would be
                covered as if it were one. False: each window on its own, whatever the
                call holds.
            histories: per window, the `hpinn.case_history.CaseHistory` of its shovel (one
                object per shovel, kept by the caller across calls; None: no history), for
                single windows streamed one call at a time. A window with a history and
                ``measured`` forces is added to it; once its history holds one whole block
                (the dataset calibration's ``block_windows`` measured windows), each gated
                latent gets the interval of the case type its shovel's Z picks
                (`hpinn.case_history.shovel_intervals`; the type in
                `WindowPrediction.case_types`), the per-file method spread over calls.
                Before that, and without forces, the per-window intervals. Ignored with
                ``one_shovel``, and where the calibration has no case types.

        Raises:
            ValueError: ``histories`` has not one entry per window.
        """
        if not windows:
            return []
        batch = _make_batch([_validate(w, i) for i, w in enumerate(windows)], self._dtype)
        return self._with_intervals(batch, predictions, material, measured, one_shovel, histories)

    def _with_intervals(
        self,
        batch: SequenceBatch,
        predictions: Sequence[WindowPrediction],
        material: Any,
        measured: Sequence[tuple[npt.ArrayLike, npt.ArrayLike] | None] | None = None,
        one_shovel: bool = False,
        histories: Sequence[CaseHistory | None] | None = None,
    ) -> list[WindowPrediction]:
        if self.calibration is None:
            return list(predictions)
        if histories is not None and len(histories) != len(predictions):
            raise ValueError(
                f"histories has {len(histories)} entries for {len(predictions)} windows"
            )
        if one_shovel and measured is not None and self.calibration.dataset is not None:
            found = file_intervals(self.model, batch, predictions, self.calibration,
                                   material=material, measured=measured)  # fmt: skip
        elif histories is not None and any(h is not None for h in histories):
            streamed = shovel_intervals(self.model, batch, predictions, self.calibration,
                                        material=material, measured=measured,
                                        histories=histories)  # fmt: skip
            return [
                replace(p, intervals=iv or None, case_types=kinds or None)
                for p, iv, kinds in zip(predictions, streamed.intervals, streamed.case_types,
                                        strict=True)
            ]  # fmt: skip
        else:
            found = window_intervals(self.model, batch, predictions, self.calibration,
                                     material=material, measured=measured)  # fmt: skip
        return [replace(p, intervals=iv or None) for p, iv in zip(predictions, found, strict=True)]
