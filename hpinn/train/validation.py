"""The validation figures of a training run: what early stopping and the checkpoint select on.

After every epoch the model predicts the validation cycles; the *score* is the mean over hoist
and crowd of RMSE / σ (σ the standard deviation of that force over the training cycles,
`force_sigma`): lower is better. It measures what the user needs (force prediction) the same
way for every kind, whatever its loss. `validation_figures` adds each force's R² and RMSE
(`hpinn.evaluate.metrics.channel_metrics`) and the validation loss terms ``loss_*``.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from torch import nn

from hpinn.evaluate.metrics import channel_metrics
from hpinn.evaluate.report import predict_batch
from hpinn.train._model import as_prepared, model_loss
from hpinn.types import LoadPrediction, SequenceBatch

__all__ = [
    "finite_or_none",
    "force_sigma",
    "motor_figures",
    "moving_average",
    "sensed_forces",
    "smoothing_window",
    "validation_figures",
]


def force_sigma(batch: SequenceBatch) -> torch.Tensor:
    """``(2,)`` float64 standard deviation of hoist and crowd force over the real samples
    (1 where a force is constant)."""
    assert batch.motor_forces is not None
    real = batch.motor_forces[batch.mask].double()  # (N, 2)
    sigma = real.std(dim=0, unbiased=False)
    return torch.where(sigma > 0, sigma, torch.ones_like(sigma))


def sensed_forces(model: nn.Module, pred: LoadPrediction, batch: SequenceBatch) -> torch.Tensor:
    """``(B, T, 2)`` the motor forces [hoist, crowd] (N) as the model's force sensors read them:
    its learned first-order lag τ ḟ_m + f_m = f per drive (`hpinn.models._drives`,
    `hpinn.physics.sensor.first_order_lag`) applied to the predicted ``pred.motor_forces``;
    the predicted forces themselves for a model without a learned sensor lag."""
    drives = getattr(model, "drives", None)
    forces = pred.motor_forces
    if drives is None or not getattr(drives, "has_lag", False):
        return forces
    with torch.no_grad():
        lagged: torch.Tensor = drives.lagged(forces, batch.dt.to(forces.dtype), batch.mask)
    return lagged


def moving_average(x: torch.Tensor, mask: torch.Tensor, window: int) -> torch.Tensor:
    """The centred moving average of ``x`` ``(B, T, C)`` over ``window`` (odd) samples along
    time, each cycle on its own real samples (``mask`` ``(B, T)``): at the ends of a cycle the
    mean of the samples the window holds; the padded steps are 0."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"moving_average: window must be odd and >= 1, got {window}")
    m = mask.to(x.dtype).unsqueeze(-1)  # (B, T, 1)
    if window == 1:
        return x * m
    b, t = x.shape[:2]
    kernel = torch.ones(1, 1, window, dtype=x.dtype)
    pad = window // 2

    def run(y: torch.Tensor) -> torch.Tensor:  # (B, T, K) -> sums over the window
        k = y.shape[-1]
        flat = y.permute(0, 2, 1).reshape(b * k, 1, t)
        out = torch.nn.functional.conv1d(flat, kernel, padding=pad)
        return out.reshape(b, k, t).permute(0, 2, 1)

    sums = run(torch.where(m > 0, x, torch.zeros_like(x)))
    counts = run(m)
    return torch.where(m > 0, sums / counts.clamp(min=1), torch.zeros_like(sums))


def smoothing_window(duration: float, dt: torch.Tensor) -> int:
    """Samples (odd) of a moving average over ``duration`` s at the batch's sampling interval
    ``dt`` ``(B,)`` (its largest): 2·round(duration / 2Δt) + 1; 1 for duration 0."""
    if duration <= 0:
        return 1
    return 2 * round(duration / (2.0 * float(dt.max()))) + 1


def validation_figures(
    model: nn.Module,
    batch: SequenceBatch,
    sigma: torch.Tensor,
    *,
    view: SequenceBatch | None = None,
    sensed: bool = False,
    smoothing: float = 0.0,
) -> dict[str, float]:
    """Validation figures: the score (mean RMSE/σ of hoist and crowd), R², RMSE, loss terms.

    Puts ``model`` in eval mode. ``view``: the model's prepared view of ``batch``
    (`hpinn.train._model.prepared_view`, computed once per run), so that the motion fusion
    of the validation cycles is not redone every epoch; the figures are the same. The loss
    terms are values only (no graph is built); a model with ``loss_and_prediction`` (the
    HPINN) gives them and the prediction from one evaluation.
    """
    model.eval()
    both = getattr(model, "loss_and_prediction", None)
    terms = None
    if callable(both) and view is not None:  # the loss and the prediction from one pass
        with as_prepared(model), torch.no_grad():
            terms, pred = both(view)
    elif view is not None:
        with as_prepared(model):
            pred = predict_batch(model, view)
    else:
        pred = predict_batch(model, batch)
    assert batch.motor_forces is not None
    if sensed:  # the measurement is the sensors' lagged view: compare like with like
        forces = sensed_forces(model, pred, batch)
        pred = dataclasses.replace(pred, hoist_force=forces[..., 0], crowd_force=forces[..., 1])
    report = motor_figures(pred, batch)
    err = pred.motor_forces.double() - batch.motor_forces.double()  # (B, T, 2)
    if smoothing > 0:  # white measurement noise averaged down, the force's shape kept
        err = moving_average(err, batch.mask, smoothing_window(smoothing, batch.dt))
    err = err[batch.mask]  # (N, 2)
    nrmse = (err.square().mean(dim=0).sqrt() / sigma).mean()
    out = {"score": float(nrmse)}
    out.update(report)
    if (
        terms is None
        and callable(getattr(model, "loss", None))
        and getattr(model, "requires_training", True)
    ):
        with torch.no_grad():
            terms = model_loss(model, view if view is not None else batch,
                               prepared=view is not None)  # fmt: skip
    if terms is not None:
        for name, value in terms.as_dict().items():
            out[f"loss_{name}"] = value
    return out


def motor_figures(pred: LoadPrediction, batch: SequenceBatch) -> dict[str, float]:
    """``hoist_r2``, ``hoist_rmse``, ``crowd_r2``, ``crowd_rmse`` (R² NaN when undefined)."""
    assert batch.motor_forces is not None
    out: dict[str, float] = {}
    for j, name in enumerate(("hoist", "crowd")):
        m = channel_metrics(pred.motor_forces[..., j], batch.motor_forces[..., j], batch.mask)
        out[f"{name}_r2"] = math.nan if m.r2 is None else m.r2
        out[f"{name}_rmse"] = m.rmse
    return out


def finite_or_none(d: dict[str, float]) -> dict[str, float | None]:
    """The figures for JSON: NaN and ±Inf become None."""
    return {k: (None if not math.isfinite(v) else v) for k, v in d.items()}
