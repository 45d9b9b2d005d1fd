"""Input features, padding handling and time derivatives shared by the sequence models."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from hpinn.physics.differentiate import differentiate
from hpinn.physics.dynamics import MotionTerms
from hpinn.physics.fusion import fuse_motion
from hpinn.types import SequenceBatch

__all__ = [
    "FEATURE_NAMES",
    "PreparedBatch",
    "hold_padding",
    "input_features",
    "masked_time_derivative",
    "sequence_lengths",
    "smooth_motion",
    "smoothing_window",
]

#: Order of the input vector x of paper §2.1: [ψ, r, ψ̇, ṙ, ψ̈, r̈, d].
FEATURE_NAMES: tuple[str, ...] = ("psi", "r", "psi_dot", "r_dot", "psi_ddot", "r_ddot", "depth")

MIN_STEPS = 3


@dataclass(frozen=True)
class PreparedBatch(SequenceBatch):
    """A model's view of a batch (held padding, denoised motion) with what depends on that
    motion alone, computed once: a training run cuts its minibatches from one such view of the
    whole dataset, so the physics of the motion is not recomputed every step of every epoch.

    Attributes:
        terms: :class:`hpinn.physics.dynamics.MotionTerms` of the (denoised) motion, or None.
        tangential: the McKyes F_t (N), ``(B, T)``, of the model's own fixed material, or None
            (a learned material, or not computed).
    """

    terms: MotionTerms | None = None
    tangential: Tensor | None = None

    @classmethod
    def of(
        cls, batch: SequenceBatch, terms: MotionTerms | None, tangential: Tensor | None
    ) -> PreparedBatch:
        """``batch`` with ``terms`` and ``tangential`` attached."""
        values = {f.name: getattr(batch, f.name) for f in fields(SequenceBatch)}
        return cls(**values, terms=terms, tangential=tangential)

    def select(self, index: Tensor | slice | list[int]) -> PreparedBatch:
        """The sub-batch of the rows ``index``, its terms and F_t included."""
        base = SequenceBatch.select(self, index)  # a PreparedBatch (dataclasses.replace)
        terms = None if self.terms is None else self.terms.select(index)
        assert isinstance(base, PreparedBatch)
        return replace(base, terms=terms)

    def to(
        self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
    ) -> SequenceBatch:
        """The motion fields moved; the attached terms are dropped (computed again)."""
        moved = SequenceBatch.to(self, dtype, device)
        return replace(moved, terms=None, tangential=None)  # type: ignore[call-arg]


def sequence_lengths(mask: Tensor) -> Tensor:
    """Number of real steps of each sequence, ``(B,)``, checking the padding is at the end.

    Raises:
        ValueError: naming ``batch.mask`` when a sequence has a gap (True after False) or fewer
            than 3 real steps (the central difference needs three).
    """
    lengths = mask.sum(dim=1)
    steps = torch.arange(mask.shape[1], device=mask.device)
    prefix = steps.unsqueeze(0) < lengths.unsqueeze(1)
    if not bool(torch.equal(prefix, mask)):
        raise ValueError(
            "batch.mask must be True on a prefix of each sequence (padding only at the end)"
        )
    if bool((lengths < MIN_STEPS).any()):
        bad = int(torch.nonzero(lengths < MIN_STEPS)[0, 0])
        raise ValueError(
            f"batch.mask: sequence {bad} has {int(lengths[bad])} real steps; "
            f"at least {MIN_STEPS} are needed for the central-difference derivative"
        )
    return lengths


def _hold(x: Tensor, mask: Tensor, last: Tensor) -> Tensor:
    """Replace padded steps of ``x`` ``(B, T, ...)`` by the value at the last real step."""
    index = last.view(-1, *([1] * (x.ndim - 1))).expand(-1, 1, *x.shape[2:])
    held = torch.gather(x, 1, index)  # (B, 1, ...)
    m = mask.view(*mask.shape, *([1] * (x.ndim - 2)))
    return torch.where(m, x, held.expand_as(x))


def hold_padding(batch: SequenceBatch) -> SequenceBatch:
    """Return ``batch`` with every padded step holding the last real sample's values.

    The models only ever read real steps to compute real outputs (the LSTMs are causal and the
    time derivative is extrapolated, see :func:`masked_time_derivative`); holding the padding makes
    every intermediate value finite whatever the padding held (zeros, NaN), so that masked
    losses and their gradients stay clean.
    """
    if bool(batch.mask.all()):  # no padding to hold (the length check still applies)
        if batch.mask.shape[1] < MIN_STEPS:
            sequence_lengths(batch.mask)  # raises, naming the short sequence
        return batch
    last = sequence_lengths(batch.mask) - 1
    changes: dict[str, Tensor] = {}
    for name in (
        "q",
        "qd",
        "qdd",
        "depth",
        "motor_forces",
        "tangential_resistance",
        "normal_resistance",
        "loaded_mass",
        "clean_motor_forces",
    ):
        value = getattr(batch, name)
        if value is not None:
            changes[name] = _hold(value, batch.mask, last)
    return replace(batch, **changes)  # type: ignore[arg-type]


def input_features(batch: SequenceBatch) -> Tensor:
    """The paper's input vector x = [ψ, r, ψ̇, ṙ, ψ̈, r̈, d] per step, ``(B, T, 7)``, SI units."""
    return torch.cat([batch.q, batch.qd, batch.qdd, batch.depth.unsqueeze(-1)], dim=-1)


def masked_time_derivative(x: Tensor, dt: Tensor, mask: Tensor) -> Tensor:
    """d/dt of a padded series ``x`` ``(B, T, ...)`` by :func:`hpinn.physics.differentiate`.

    Second-order central differences inside each sequence and second-order one-sided stencils
    at its first and last *real* sample, so every real step's derivative depends on real samples
    only; padded steps get 0.

    Args:
        x: ``(B, T, ...)`` series.
        dt: ``(B,)`` sampling intervals (s).
        mask: ``(B, T)`` real samples (a prefix of each row).
    """
    full = bool(mask.all())  # no padding: the plain stencils, without the mask's checks
    return differentiate(x, dt, dim=1, mask=None if full else mask)


#: Polynomial degree of the motion smoother (exact on cubic motion, :func:`smooth_motion`).
SMOOTHING_POLYORDER = 3


def smoothing_window(duration: float, dt: float, steps: int) -> int | None:
    """Odd Savitzky–Golay window (samples) of ``duration`` seconds for one sequence.

    W = 2·round(duration / (2Δt)) + 1, shrunk to the longest odd window the sequence holds;
    None (no smoothing) when that is shorter than ``SMOOTHING_POLYORDER + 2`` samples or when
    ``duration`` is 0.
    """
    if duration <= 0:
        return None
    window = 2 * round(duration / (2.0 * dt)) + 1
    window = min(window, steps if steps % 2 == 1 else steps - 1)
    return window if window >= SMOOTHING_POLYORDER + 2 else None


def smooth_motion(batch: SequenceBatch, duration: float) -> SequenceBatch:
    """The batch with its measured motion denoised over ``duration`` seconds.

    Measured joint positions, velocities and accelerations carry independent per-sample noise
    (conventions §4); the physics terms of a model (gravity torque, Coriolis, McKyes speed, the
    load's swept volume) would pass that noise straight into the predicted forces. q and q̇ are
    replaced by their kinematically consistent least-squares fusion and q̈ by its cubic
    Savitzky–Golay smoothing (:func:`hpinn.physics.fusion.fuse_motion`), whose window W is
    ``duration`` seconds: the same at any sampling rate, and each sequence gets
    :func:`smoothing_window` of its own Δt and length, so that a sequence's result never
    depends on the other sequences of the batch. Depth, forces and latent channels are left
    as they are. Expects held padding (:func:`hold_padding`).
    """
    if duration <= 0:
        return batch
    b, steps = batch.mask.shape
    lengths = [steps] * b if bool(batch.mask.all()) else batch.mask.sum(dim=1).tolist()
    dts = batch.dt.tolist()
    windows = [smoothing_window(duration, dt, int(n)) for dt, n in zip(dts, lengths, strict=True)]
    distinct = sorted({w for w in windows if w is not None})
    if len(distinct) == 1 and None not in windows:  # one window for all: no row selection
        fused = fuse_motion(batch.q, batch.qd, batch.qdd, batch.dt, window=distinct[0],
                            mask=batch.mask)  # fmt: skip
        return replace(batch, q=fused.position, qd=fused.velocity, qdd=fused.acceleration)
    q, qd, qdd = batch.q.clone(), batch.qd.clone(), batch.qdd.clone()
    for window in distinct:
        rows = torch.tensor([i for i, w in enumerate(windows) if w == window], dtype=torch.long)
        fused = fuse_motion(batch.q[rows], batch.qd[rows], batch.qdd[rows], batch.dt[rows],
                            window=window, mask=batch.mask[rows])  # fmt: skip
        q[rows], qd[rows], qdd[rows] = fused.position, fused.velocity, fused.acceleration
    return replace(batch, q=q, qd=qd, qdd=qdd)
