"""Sensor dynamics: the first-order lag of a measured signal, as an exact discrete filter.

A force transducer, its amplifier and the drive's current loop do not report the motor
force f(t) but a lagged f_m(t) with

    τ ḟ_m + f_m = f,        τ ≥ 0 (s) the time constant,                              (1)

the first-order (RC) sensor model of instrumentation texts, e.g. E. O. Doebelin,
*Measurement Systems: Application and Design* (McGraw-Hill, 5th ed. 2004), ch. 3, "first-order
instrument". :func:`first_order_lag` integrates (1) exactly for an input that is linear
between samples (first-order hold): with h the sampling interval, a = e^{−h/τ} and
c = (τ/h)(1 − a),

    y_k = a y_{k−1} + (1 − c) u_k + (c − a) u_{k−1},                                 (2)

exact for steps held over a sample (from the state), ramps and any piecewise-linear input,
unconditionally stable, y = u at τ = 0, unit gain at steady state. The filter runs along the
time axis in blocks (a small lower-triangular matrix of powers of a per block, the state
carried across blocks), so it is batched and differentiable in u and τ without a Python loop
over every step.

Pure, batched, float32 and float64.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["first_order_lag"]

#: Steps per block of :func:`first_order_lag` (memory B·C·block² per block).
LAG_BLOCK = 64


def first_order_lag(
    u: Tensor,
    tau: float | Tensor,
    dt: float | Tensor,
    mask: Tensor | None = None,
    initial: Tensor | None = None,
    *,
    block: int = LAG_BLOCK,
) -> Tensor:
    """The exact first-order lag (2) of ``u`` along its time axis (dim 1).

    Args:
        u: the input f, ``(B, T)`` or ``(B, T, C)`` (any unit; the output has the same).
        tau: τ ≥ 0 (s): a float or a tensor broadcastable to ``(B,)`` / ``(B, C)`` (e.g. one
            learned τ per channel, shape ``(C,)``).
        dt: sampling interval h > 0 (s): a float or ``(B,)`` (one per sequence).
        mask: ``(B, T)`` bool, True on real samples; the sequences are padded at the end and
            the padded steps are returned as they came in (untouched; they never influence a
            real step, NaN included). None: every step is real.
        initial: the state y_0 at the first sample, ``(B,)`` / ``(B, C)``; None: y_0 = u_0
            (the sensor at rest at the start).
        block: steps per block of the computation (see the module docstring).

    Returns:
        f_m, the same shape as ``u``.

    Raises:
        ValueError: ``u`` not 2-D or 3-D, or ``block`` < 1.
    """
    if u.ndim not in (2, 3):
        raise ValueError(f"first_order_lag: u must be (B, T) or (B, T, C), got {tuple(u.shape)}")
    if block < 1:
        raise ValueError(f"first_order_lag: block must be >= 1, got {block}")
    squeeze = u.ndim == 2
    x = u.unsqueeze(-1) if squeeze else u
    b, t, ch = x.shape
    if mask is not None:
        x = torch.where(mask.unsqueeze(-1), x, torch.zeros_like(x))
    h = torch.as_tensor(dt, dtype=x.dtype, device=x.device).reshape(-1, 1)  # (B or 1, 1)
    tau_t = torch.as_tensor(tau, dtype=x.dtype, device=x.device)
    tau_t = tau_t.reshape(-1, 1) if squeeze and tau_t.ndim == 1 else tau_t
    ratio = (h / tau_t.clamp_min(1e-20)).expand(b, ch)  # h/τ, (B, C)
    a = torch.exp(-ratio)
    c = -torch.expm1(-ratio) / ratio  # (τ/h)(1 − a), → 0 as τ → 0
    w = (1 - c).unsqueeze(1) * x[:, 1:] + (c - a).unsqueeze(1) * x[:, :-1]  # (B, T−1, C)
    y0 = x[:, 0] if initial is None else (initial.unsqueeze(-1) if squeeze else initial)
    y0 = y0.expand(b, ch)
    pieces = [y0.unsqueeze(1)]
    prev = y0
    steps = torch.arange(min(block, max(t - 1, 1)), dtype=x.dtype, device=x.device)
    # one h/τ for every sequence and channel, no gradient (e.g. a given sensor lag applied to
    # many regressor columns): the powers are one (l, l) matrix, not one per (B, C)
    first = ratio.reshape(-1)[:1]
    uniform = not ratio.requires_grad and bool((ratio == first).all())
    for start in range(0, t - 1, block):
        wb = w[:, start : start + block].transpose(1, 2)  # (B, C, l)
        n = wb.shape[-1]
        lag = steps[:n].unsqueeze(1) - steps[:n].unsqueeze(0)  # i − j
        lower = lag >= 0
        r = first.reshape(()) if uniform else ratio[..., None, None]
        powers = torch.where(
            lower, torch.exp(-r * lag.clamp_min(0)), torch.zeros((), dtype=x.dtype)
        )  # a^{i−j}, (B, C, l, l), or (l, l) when uniform
        if uniform:
            carry = torch.exp(-r * (steps[:n] + 1))  # a^{i+1}, (l,)
            yb = wb @ powers.transpose(0, 1) + carry * prev.unsqueeze(-1)
        else:
            carry = torch.exp(-ratio.unsqueeze(-1) * (steps[:n] + 1))  # a^{i+1}, (B, C, l)
            yb = (powers @ wb.unsqueeze(-1)).squeeze(-1) + carry * prev.unsqueeze(-1)
        pieces.append(yb.transpose(1, 2))
        prev = yb[..., -1]
    y = torch.cat(pieces, dim=1)
    if mask is not None:
        y = torch.where(mask.unsqueeze(-1), y, u.unsqueeze(-1) if squeeze else u)
    return y.squeeze(-1) if squeeze else y
