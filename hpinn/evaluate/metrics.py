"""Prediction metrics of the paper (Eqs. 18–20) exactly as conventions §5 defines them.

For one output channel with predictions ŷ and truths y over N cycles (cycle i has T_i real,
unmasked samples):

* R² (Eq. 18) is the **mean over cycles of the per-cycle R²**:
  R² = (1/N') Σ_i [1 − Σ_t (ŷ_t⁽ⁱ⁾ − y_t⁽ⁱ⁾)² / Σ_t (y_t⁽ⁱ⁾ − ȳ⁽ⁱ⁾)²], where ȳ⁽ⁱ⁾ is cycle i's
  mean. A cycle whose truth is constant (zero variance, e.g. F_n of a cycle that never enters
  the pile) has no R²; it is left out of the mean and N' counts the cycles that have one
  (``r2_cycles``). With no such cycle R² is None.
* MAE (Eq. 19) and RMSE (Eq. 20) **pool every real sample of every cycle**:
  MAE = Σ|ŷ − y| / Σ_i T_i, RMSE = √(Σ(ŷ − y)² / Σ_i T_i). (For equal-length cycles this is
  the paper's mean of per-cycle means; for unequal lengths each sample weighs the same.)

Units are those of the channel: newtons for forces, kilograms for the loaded mass. Padded
samples (``mask`` False) never count. Everything is computed in float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

if TYPE_CHECKING:
    from hpinn.data import Dataset

__all__ = ["ChannelMetrics", "channel_metrics", "noise_ceiling"]


@dataclass(frozen=True)
class ChannelMetrics:
    """Metrics of one output channel.

    Attributes:
        r2: mean per-cycle R² (dimensionless), or None when no cycle has a varying truth.
        mae: pooled mean absolute error (channel unit).
        rmse: pooled root-mean-square error (channel unit).
        r2_cycles: number of cycles averaged in ``r2``.
        samples: number of real samples pooled in ``mae`` and ``rmse``.
    """

    r2: float | None
    mae: float
    rmse: float
    r2_cycles: int
    samples: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "r2": self.r2,
            "mae": self.mae,
            "rmse": self.rmse,
            "r2_cycles": self.r2_cycles,
            "samples": self.samples,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ChannelMetrics:
        return cls(
            r2=None if d["r2"] is None else float(d["r2"]),
            mae=float(d["mae"]),
            rmse=float(d["rmse"]),
            r2_cycles=int(d["r2_cycles"]),
            samples=int(d["samples"]),
        )


def channel_metrics(
    prediction: Tensor, truth: Tensor, mask: Tensor | None = None
) -> ChannelMetrics:
    """R², MAE and RMSE of one channel (conventions §5, paper Eqs. 18–20).

    Args:
        prediction: ``(B, T)`` predicted values ŷ (channel unit, e.g. N).
        truth: ``(B, T)`` true values y (same unit).
        mask: ``(B, T)`` bool, True on real samples; None means all samples are real.

    Returns:
        `ChannelMetrics`.

    Raises:
        ValueError: shapes differ, are not 2-D, the mask is not bool, or no sample is real.
    """
    if prediction.shape != truth.shape or prediction.ndim != 2:
        raise ValueError(
            f"prediction and truth must both be (B, T); got {tuple(prediction.shape)} and "
            f"{tuple(truth.shape)}"
        )
    if mask is None:
        mask = torch.ones(truth.shape, dtype=torch.bool, device=truth.device)
    if mask.shape != truth.shape or mask.dtype != torch.bool:
        raise ValueError(f"mask must be a bool (B, T) tensor like truth, got {mask.dtype}")
    w = mask.to(torch.float64)
    y = truth.detach().to(torch.float64) * w
    err = (prediction.detach().to(torch.float64) - truth.detach().to(torch.float64)) * w
    samples = int(w.sum().item())
    if samples == 0:
        raise ValueError("no real (unmasked) sample to evaluate")
    mae = float(err.abs().sum().item() / samples)
    rmse = math.sqrt(float((err**2).sum().item()) / samples)

    counts = w.sum(dim=1)  # (B,)
    mean = y.sum(dim=1) / counts.clamp_min(1.0)
    sst = (((truth.detach().to(torch.float64) - mean[:, None]) * w) ** 2).sum(dim=1)
    sse = (err**2).sum(dim=1)
    scale = (y**2).sum(dim=1) / counts.clamp_min(1.0)  # mean square, for a relative threshold
    has_r2 = (counts >= 2) & (sst > 1e-24 * scale.clamp_min(1e-300) * counts)
    n_r2 = int(has_r2.sum().item())
    r2 = float((1.0 - sse[has_r2] / sst[has_r2]).mean().item()) if n_r2 else None
    return ChannelMetrics(r2=r2, mae=mae, rmse=rmse, r2_cycles=n_r2, samples=samples)


def noise_ceiling(dataset: Dataset) -> dict[str, float | None]:
    """R² of the *clean truth* against the noisy targets on the test split, per motor force.

    No model can beat it on average against the noisy targets: it is what a perfect
    prediction of the noise-free force scores (paper Eq. 18), set by the noise amplitude and
    by how much each force varies within a cycle. Empty when the data carries no clean
    motor forces (field data).
    """
    split = dataset.meta.split
    batch = dataset.to_batch(split.test if split is not None else None)
    if batch.clean_motor_forces is None or batch.motor_forces is None:
        return {}
    out: dict[str, float | None] = {}
    for j, ch in enumerate(("hoist_force", "crowd_force")):
        m = channel_metrics(
            batch.clean_motor_forces[..., j], batch.motor_forces[..., j], batch.mask
        )
        out[ch] = m.r2
    return out
