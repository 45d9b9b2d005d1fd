"""Kinematically consistent estimate of a joint's motion from noisy q, q̇ and q̈ samples.

A shovel's joint position, velocity and acceleration channels are measured (or logged)
separately and each carries its own per-sample noise (conventions §4: x·(1 + ε), independently per
sample and channel). Physics terms evaluated on the raw samples — gravity torque, inertia,
Coriolis, the McKyes speed — pass that noise straight into predicted forces. The three
channels are redundant: the velocity is the time derivative of the position. This module
fuses them by weighted least squares (a discrete smoothing spline whose roughness penalty is
the measured derivative itself):

    x̂ = argmin_x Σ_i (x_i − x̃_i)²/σ₀² + Σ_i ((D₁x)_i − ẋ̃_i)²/σ₁² + Σ_i ((D₂x)_i − ẍ̃_i)²/σ₂²

with x̃, ẋ̃, ẍ̃ the measured position (rad or m), velocity (per s) and acceleration (per s²),
D₁, D₂ the second-order central-difference operators of :mod:`hpinn.physics.differentiate`
(one-sided at the ends, 1/Δt and 1/Δt² included) and σ₀², σ₁², σ₂² the channels' noise
variances. The minimiser solves the normal equations

    (I/σ₀² + D₁ᵀD₁/σ₁² + D₂ᵀD₂/σ₂²) x̂ = x̃/σ₀² + D₁ᵀẋ̃/σ₁² + D₂ᵀẍ̃/σ₂²       (SPD, banded)

and the fused velocity is D₁x̂. Differentiating twice amplifies what noise is left, so the
fused acceleration is the measured one, Savitzky–Golay smoothed (:func:`smooth`).

The variances are estimated from the data, per sequence and channel: the residual r = x̃ − S x̃
of the cubic Savitzky–Golay smoother S of window W has variance σ²(1 − g_W) for white noise,
g_W the smoother's centre gain (:func:`savgol_gain`), so σ̂² = mean(r²) / (1 − g_W). On
noise-free data every σ̂² is tiny and x̂ stays on the samples. Reference: weighted least-squares
fusion of redundant kinematic measurements, e.g. Crassidis & Junkins, *Optimal Estimation of
Dynamic Systems* (2012), §1.2 and §5.4 (fixed-interval smoothing as one least-squares problem).
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from hpinn.physics.differentiate import _DENSE_STEPS, _dense_operator, differentiate, smooth

__all__ = ["FusedMotion", "FusionError", "fuse_motion", "noise_variance", "savgol_gain"]


class FusedMotion(NamedTuple):
    """Fused motion, each ``(B, T, C)`` in the units of the inputs (x, x per s, x per s²)."""

    position: Tensor
    velocity: Tensor
    acceleration: Tensor


@lru_cache(maxsize=64)
def savgol_gain(window: int, polyorder: int = 3) -> float:
    """Centre gain g_W of the degree-p Savitzky–Golay smoother: its white-noise variance ratio.

    Equals the centre weight of the smoothing stencil (the stencil is a projection row, so the
    sum of its squares equals its centre weight); for p = 3 and W = 2h + 1 it is
    3(3h² + 3h − 1) / ((2h − 1)(2h + 1)(2h + 3)).
    """
    from hpinn.physics.differentiate import _stencils

    st = _stencils(0, window, polyorder)
    return float(st.table[st.half, st.half])


def noise_variance(x: Tensor, *, window: int, mask: Tensor | None = None) -> Tensor:
    """σ̂² of white noise on ``x`` ``(B, T, C)`` along T, per sequence and channel ``(B, C)``.

    σ̂² = mean over real samples of (x − S_W x)², divided by 1 − g_W (module docstring), with a
    floor of (1e-12 · RMS(x))² so that noise-free series get a finite, tiny variance.
    """
    return _variance(x, smooth(x, dim=1, window=window, mask=mask), window, mask)


def _variance(x: Tensor, smoothed: Tensor, window: int, mask: Tensor | None) -> Tensor:
    """:func:`noise_variance` given ``smoothed`` = S_W x."""
    residual = x - smoothed
    if mask is None:
        mask = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
    m = mask.unsqueeze(-1).to(x.dtype)
    count = m.sum(dim=1).clamp(min=1)
    mean_sq = (residual.square() * m).sum(dim=1) / count
    power = (x.square() * m).sum(dim=1) / count
    floor = (1e-12 * power.sqrt()).square() + torch.finfo(x.dtype).tiny
    return torch.maximum(mean_sq / (1.0 - savgol_gain(window)), floor)


#: Cap of the weight ratios σ₀²/σ_k²Δt^2k: a noise-free derivative channel would otherwise
#: make the identity term vanish against DₖᵀDₖ (singular on constants), and the normal
#: equations with it; at 1e12 they stay well-posed in float64 and x̂ is still D-consistent.
MAX_RATIO = 1e12

#: Half-bandwidth of the normal equations: D₂'s end rows span 4 samples, so D₂ᵀD₂ couples
#: samples up to 3 apart (D₁ᵀD₁: 2).
_BANDWIDTH = 3


class _Operator(NamedTuple):
    """The rows of a difference operator for Δt = 1 (row i is Σ_w coeffs[i, w] x[cols[i, w]]),
    for its transpose and Gram matrix; D x itself is :func:`differentiate`."""

    coeffs: Tensor  # (T, W) float64
    cols: Tensor  # (T, W) long

    def transpose_apply(self, y: Tensor) -> Tensor:
        """Dᵀ y for rows ``(N, T)``."""
        contributions = (y.unsqueeze(-1) * self.coeffs.to(y.dtype)).reshape(y.shape[0], -1)
        return torch.zeros_like(y).index_add_(1, self.cols.reshape(-1), contributions)

    def gram_band(self, bandwidth: int) -> Tensor:
        """Lower bands of DᵀD, ``(bandwidth + 1, T)``: ``band[k, j]`` = (DᵀD)[j + k, j]."""
        steps, width = self.cols.shape
        band = torch.zeros(bandwidth + 1, steps, dtype=torch.float64)
        for w1 in range(width):
            for w2 in range(width):
                offset = self.cols[:, w1] - self.cols[:, w2]
                keep = (offset >= 0) & (offset <= bandwidth)
                value = self.coeffs[:, w1] * self.coeffs[:, w2]
                band.index_put_((offset[keep], self.cols[keep, w2]), value[keep], accumulate=True)
        return band


@lru_cache(maxsize=64)
def _operator(steps: int, order: int) -> _Operator:
    """The plain central-difference operator of :func:`differentiate` (ends one-sided)."""
    with torch.inference_mode(False):  # cached: an ordinary tensor even under inference_mode
        return _build_operator(steps, order)


def _build_operator(steps: int, order: int) -> _Operator:
    from hpinn.physics.differentiate import _stencils

    st = _stencils(order, None, 3)
    i = torch.arange(steps)
    h = st.half
    from_end = steps - 1 - i
    row = torch.where(i < h, i, torch.where(from_end < h, 2 * h - from_end, torch.full_like(i, h)))
    start = torch.where(
        i < h, torch.zeros_like(i), torch.where(from_end < h, steps - st.end_width, i - h)
    )
    cols = (start.unsqueeze(1) + torch.arange(st.width)).clamp(max=steps - 1)
    return _Operator(coeffs=st.table[row].clone(), cols=cols)


class FusionError(ValueError):
    """The normal equations of one system are not numerically positive definite (or not
    finite): inputs far outside any physical range (e.g. ψ̇ = 1e200). ``system`` is the row of
    the ``(N, T)`` right-hand side, ``step`` the sample where the factorisation failed."""

    def __init__(self, message: str, *, system: int, step: int) -> None:
        super().__init__(message)
        self.system = system
        self.step = step


def _banded_cholesky_solve(band: Tensor, rhs: Tensor) -> Tensor:
    """Solve A x = rhs for SPD banded A given by its lower bands ``(N, p + 1, T)``; rhs ``(N, T)``.

    Banded Cholesky A = L Lᵀ and the two triangular solves (Golub & Van Loan, *Matrix
    Computations*, Alg. 4.3.5 and 4.3.6) by LAPACK ``dpbtrf``/``dpbtrs``, O(N T p²). The N
    systems are solved as ONE block-diagonal banded system of N·T unknowns: each system's last
    k entries of band k are zero (they would couple it to the next), so the factor of the
    stack is the stack of the factors, operation for operation, and nothing loops in Python.

    Raises:
        FusionError: a system is not finite or not positive definite (names the system and
            the sample).
    """
    ab = band.detach().double().cpu().numpy()
    b = rhs.detach().double().cpu().numpy()
    out = torch.from_numpy(_banded_solve_numpy(ab, b))
    return out.to(device=rhs.device, dtype=rhs.dtype)


def _banded_solve_numpy(ab: npt.NDArray[np.float64], b: npt.NDArray[np.float64]
                        ) -> npt.NDArray[np.float64]:  # fmt: skip
    """:func:`_banded_cholesky_solve` on float64 arrays: bands ``(N, p + 1, T)``, rhs ``(N, T)``."""
    from scipy.linalg import lapack

    n, width, steps = ab.shape
    total = float(ab.sum()) + float(b.sum())  # finite: every value is (a fast check)
    bad: npt.NDArray[np.bool_] = np.zeros(n, dtype=bool)
    if not np.isfinite(total):
        bad = np.asarray(~(np.isfinite(ab).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)))
    if bad.any():
        system = int(np.flatnonzero(bad)[0])
        step = int(np.flatnonzero(~np.isfinite(b[system]) | ~np.isfinite(ab[system]).all(0))[0])
        raise FusionError(
            f"motion fusion: the normal equations of system {system} are not finite at sample "
            f"{step}",
            system=system,
            step=step,
        )
    stacked = np.ascontiguousarray(ab.transpose(1, 0, 2).reshape(width, n * steps))
    for k in range(1, width):  # never couple one system to the next
        stacked.reshape(width, n, steps)[k, :, steps - k :] = 0.0
    chol, info = lapack.dpbtrf(stacked, lower=1)
    if info != 0:
        column = (info - 1) if info > 0 else 0
        system, step = divmod(column, steps)
        raise FusionError(
            f"motion fusion: the normal equations of system {system} are not positive definite "
            f"at sample {step} (LAPACK dpbtrf info {info})",
            system=system,
            step=step,
        )
    x, info = lapack.dpbtrs(chol, b.reshape(n * steps, 1), lower=1)
    if info != 0:  # pragma: no cover - dpbtrs fails only on malformed arguments
        raise ValueError(f"motion fusion: LAPACK dpbtrs failed (info {info})")
    return np.ascontiguousarray(x.reshape(n, steps))


class _BandedSolve(torch.autograd.Function):
    """x = A⁻¹ b through `_banded_cholesky_solve`, with its adjoint: for symmetric A,
    ∂L/∂b = A⁻¹ ∂L/∂x (the same banded solve) and ∂L/∂A = −(∂L/∂b) xᵀ, collected on the stored
    lower bands (band k, column j holds A[j + k, j] = A[j, j + k], so it receives
    −(g[j + k] x[j] + g[j] x[j + k]) for k > 0 and −g[j] x[j] on the diagonal)."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, band: Tensor, rhs: Tensor) -> Tensor:
        x = _banded_cholesky_solve(band, rhs)
        ctx.save_for_backward(band, x)
        return x

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad: Tensor) -> tuple[Tensor, Tensor]:
        band, x = ctx.saved_tensors  # type: ignore[attr-defined]
        g = _banded_cholesky_solve(band, grad)
        steps = x.shape[-1]
        grad_band = torch.zeros_like(band)
        grad_band[:, 0] = -g * x
        for k in range(1, band.shape[1]):  # p + 1 bands (a handful), not the samples
            grad_band[:, k, : steps - k] = -(
                g[:, k:] * x[:, : steps - k] + g[:, : steps - k] * x[:, k:]
            )
        return grad_band, g


@lru_cache(maxsize=64)
def _gram_bands(steps: int) -> tuple[Tensor, Tensor]:
    """Lower bands of D₁ᵀD₁ and D₂ᵀD₂ for ``steps`` samples (Δt = 1)."""
    with torch.inference_mode(False):  # cached: an ordinary tensor even under inference_mode
        return (
            _operator(steps, 1).gram_band(_BANDWIDTH),
            _operator(steps, 2).gram_band(_BANDWIDTH),
        )


def _solve(x: Tensor, v: Tensor, a: Tensor, ratios: tuple[Tensor, Tensor]) -> Tensor:
    """x̂ of rows ``(N, L)`` in Δt = 1 form, with the variance ratios σ₀²/σ_k² ``(N,)``."""
    steps = x.shape[1]
    d1, d2 = _operator(steps, 1), _operator(steps, 2)
    r1, r2 = (r.unsqueeze(-1) for r in ratios)
    k1, k2 = (band.to(device=x.device, dtype=x.dtype) for band in _gram_bands(steps))
    band = r1.unsqueeze(-1) * k1 + r2.unsqueeze(-1) * k2  # (N, p + 1, L)
    band[:, 0] += 1.0
    rhs = x + r1 * d1.transpose_apply(v) + r2 * d2.transpose_apply(a)
    if torch.is_grad_enabled() and (rhs.requires_grad or band.requires_grad):
        # the trajectory optimiser differentiates through the fusion
        out: Tensor = _BandedSolve.apply(band, rhs)  # type: ignore[no-untyped-call]
        return out
    return _banded_cholesky_solve(band, rhs)


def fuse_motion(
    position: Tensor,
    velocity: Tensor,
    acceleration: Tensor,
    dt: Tensor,
    *,
    window: int,
    mask: Tensor | None = None,
) -> FusedMotion:
    """Least-squares fusion of measured position, velocity and acceleration (module docstring).

    Args:
        position: ``(B, T, C)`` measured x̃ (e.g. C = 2 for [ψ rad, r m]).
        velocity: ``(B, T, C)`` measured ẋ̃ (per s).
        acceleration: ``(B, T, C)`` measured ẍ̃ (per s²).
        dt: ``(B,)`` sampling interval Δt of each sequence (s).
        window: odd Savitzky–Golay window W (samples, ≥ 5) of the noise estimate and of the
            acceleration smoother.
        mask: optional ``(B, T)`` bool, True on each sequence's real prefix; padded samples
            are returned unchanged.

    Returns:
        :class:`FusedMotion` (position x̂, velocity D₁x̂, smoothed acceleration).

    Raises:
        ValueError: a window the smoother rejects or a sequence shorter than the window.
        FusionError: (a ValueError) the normal equations of a sequence are not finite or not
            positive definite: ``system`` is the index of that sequence in the batch, ``step``
            the sample, and the message carries ``at index (b, t)``.
    """
    _, steps, channels = position.shape
    dtype = position.dtype
    if mask is not None and bool(mask.all()):
        mask = None  # no padding: every sequence is one system of `steps` samples
    inputs = (position, velocity, acceleration, dt)
    on_cpu = all(t.device.type == "cpu" for t in inputs)
    graph = torch.is_grad_enabled() and any(t.requires_grad for t in inputs)
    if steps <= _DENSE_STEPS and on_cpu and not graph:
        if mask is None:
            return _fuse_dense(position, velocity, acceleration, dt, window, None)
        lengths = mask.sum(dim=1)
        if _is_prefix(mask, lengths) and int(lengths.min()) >= window:
            return _fuse_dense(position, velocity, acceleration, dt, window, lengths)
    # float64 inside: the normal equations mix terms of very different size
    position, velocity, acceleration = (t.double() for t in (position, velocity, acceleration))
    # one smoothing pass for all three channels: the noise estimates and the acceleration
    stacked = torch.cat([position, velocity, acceleration], dim=-1)  # (B, T, 3C)
    smoothed = smooth(stacked, dim=1, window=window, mask=mask)
    variances = _variance(stacked, smoothed, window, mask)  # (B, 3C)
    var = [variances[:, k * channels : (k + 1) * channels] for k in range(3)]
    acc = smoothed[..., 2 * channels :]
    groups: list[tuple[Tensor | None, int]] = [(None, steps)]  # (rows, length); None: all rows
    if mask is not None:
        lengths = mask.sum(dim=1)
        groups = [
            (torch.nonzero(lengths == length).squeeze(1), length)
            for length in torch.unique(lengths).tolist()
        ]
    pos_out, vel_out = position, velocity
    for rows, length in groups:
        if rows is None:
            pos, vel, accel, step_dt = position, velocity, acceleration, dt.double()
            var_rows = var
        else:
            pos, vel, accel = (t[rows, :length] for t in (position, velocity, acceleration))
            step_dt = dt[rows].double()
            var_rows = [w[rows] for w in var]
        h = step_dt.view(-1, 1, 1)  # (n, 1, 1)
        n = pos.shape[0]

        def flat(t: Tensor, length: int = length) -> Tensor:  # (n, L, C) -> (n·C, L)
            return t.permute(0, 2, 1).reshape(-1, length)

        # Δt = 1 form: x stays, ẋ·Δt and ẍ·Δt² are per-sample differences.
        x = flat(pos)
        v = flat(vel * h)
        a = flat(accel * h.square())
        v0, v1, v2 = (w.reshape(-1) for w in var_rows)  # (n·C,), n-major like `flat`
        step = h.view(-1, 1).expand(-1, channels).reshape(-1)
        ratios = (
            (v0 / (v1 * step.square())).clamp(max=MAX_RATIO),
            (v0 / (v2 * step.pow(4))).clamp(max=MAX_RATIO),
        )
        try:
            fused = _solve(x, v, a, ratios)  # (n·C, L)
        except FusionError as exc:
            window, channel = divmod(exc.system, channels)
            index = window if rows is None else int(rows[window])
            raise FusionError(
                f"motion fusion failed for window {index}, channel {channel} at index "
                f"({index}, {exc.step}): {exc}; the motion lies far outside any physical range "
                "(check units and magnitudes of the positions and their derivatives)",
                system=index,
                step=exc.step,
            ) from exc
        fused_rows = fused.view(n, channels, length).permute(0, 2, 1)  # (n, L, C)
        fused_vel = differentiate(fused_rows, step_dt, dim=1)
        if rows is None:
            pos_out, vel_out = fused_rows, fused_vel
        else:
            if pos_out is position:
                pos_out, vel_out = position.clone(), velocity.clone()
            pos_out[rows, :length] = fused_rows
            vel_out[rows, :length] = fused_vel
    return FusedMotion(pos_out.to(dtype), vel_out.to(dtype), acc.to(dtype))


@lru_cache(maxsize=64)
def _dense_arrays(steps: int, window: int) -> tuple[npt.NDArray[np.float64], ...]:
    """For :func:`_fuse_dense`: the smoother S_W, D₁, D₂ as dense ``(T, T)`` float64 arrays
    (Δt = 1) and the lower bands of D₁ᵀD₁, D₂ᵀD₂ ``(p + 1, T)``."""
    smoother = _dense_operator(0, window, 3, steps, torch.float64, torch.device("cpu"))
    d1, d2 = (_dense_operator(k, None, 3, steps, torch.float64, torch.device("cpu"))
              for k in (1, 2))  # fmt: skip
    k1, k2 = _gram_bands(steps)
    return tuple(t.numpy().copy() for t in (smoother, d1, d2, k1, k2))


def _is_prefix(mask: Tensor, lengths: Tensor) -> bool:
    """Whether ``mask`` ``(B, T)`` is True exactly on the first ``lengths`` samples of a row."""
    steps = torch.arange(mask.shape[1], device=mask.device)
    return bool(torch.equal(steps < lengths.unsqueeze(1), mask))


def _fuse_dense(position: Tensor, velocity: Tensor, acceleration: Tensor, dt: Tensor,
                window: int, lengths: Tensor | None) -> FusedMotion:  # fmt: skip
    """:func:`fuse_motion` of short series (T ≤ 128) without a gradient: the same equations on
    float64 arrays, each operator a cached dense (T, T) matrix (the smoother and D₁, D₂ of
    :mod:`hpinn.physics.differentiate`), in a few NumPy calls instead of a hundred small
    tensor operations; equal to the tensor path to float64 rounding. Padded rows (``lengths``)
    are fused per length, each on its real samples alone (padding returned unchanged), so a
    series' result is the same alone or in any batch."""
    dtype = position.dtype
    # float64 copies (NumPy's conversion costs half of torch's on these small arrays)
    pos, vel, acc = (t.detach().numpy().astype(np.float64) for t in (position, velocity,
                                                                      acceleration))  # fmt: skip
    h = dt.detach().numpy().astype(np.float64)  # (n,)
    with np.errstate(all="ignore"):  # an overflow is a FusionError below, as on the tensor path
        if lengths is None:
            return FusedMotion(*(_to_tensor(t, dtype)
                                 for t in _fuse_arrays(pos, vel, acc, h, window)))  # fmt: skip
        outs = [pos.copy(), vel.copy(), acc.copy()]
        by_length = lengths.numpy()
        for length in np.unique(by_length).tolist():
            rows = np.flatnonzero(by_length == length)
            part = (pos[rows, :length], vel[rows, :length], acc[rows, :length])
            try:
                fused = _fuse_arrays(*part, h[rows], window)
            except FusionError as exc:
                index = int(rows[exc.system])
                raise FusionError(str(exc).replace(f"window {exc.system},", f"window {index},")
                                  .replace(f"({exc.system}, ", f"({index}, "),
                                  system=index, step=exc.step) from exc  # fmt: skip
            for out, value in zip(outs, fused, strict=True):
                out[rows, :length] = value
    return FusedMotion(*(_to_tensor(t, dtype) for t in outs))


def _to_tensor(arr: npt.NDArray[np.float64], dtype: torch.dtype) -> Tensor:
    """``torch.from_numpy(arr).to(dtype)``, converted by NumPy for float32 (half the cost)."""
    if dtype == torch.float32:
        return torch.from_numpy(arr.astype(np.float32))
    return torch.from_numpy(arr).to(dtype)


def _fuse_arrays(pos: npt.NDArray[np.float64], vel: npt.NDArray[np.float64],
                 acc: npt.NDArray[np.float64], h: npt.NDArray[np.float64], window: int,
                 ) -> tuple[npt.NDArray[np.float64], ...]:  # fmt: skip
    """The body of :func:`_fuse_dense` on float64 arrays ``(n, T, C)`` of one length and Δt
    ``(n,)``: fused position, velocity and smoothed acceleration, ``(n, T, C)`` each."""
    n, steps, channels = pos.shape
    smoother, d1, d2, k1, k2 = _dense_arrays(steps, window)
    stacked = np.concatenate([pos, vel, acc], axis=-1)  # (n, T, 3C)
    smoothed = np.matmul(smoother, stacked)
    mean_sq = np.square(stacked - smoothed).sum(axis=1) / steps  # (n, 3C)
    power = np.square(stacked).sum(axis=1) / steps
    floor = np.square(1e-12 * np.sqrt(power)) + np.finfo(np.float64).tiny
    variances = np.maximum(mean_sq / (1.0 - savgol_gain(window)), floor)
    v0, v1, v2 = (variances[:, k * channels : (k + 1) * channels].reshape(-1) for k in range(3))
    step = np.repeat(h, channels)  # (n·C,), n-major like the rows below
    ratio1 = np.minimum(v0 / (v1 * step**2), MAX_RATIO)
    ratio2 = np.minimum(v0 / (v2 * step**4), MAX_RATIO)
    # Δt = 1 form, rows (n·C, T): x stays, ẋ·Δt and ẍ·Δt² are per-sample differences
    x = pos.transpose(0, 2, 1).reshape(-1, steps)
    v = vel.transpose(0, 2, 1).reshape(-1, steps) * step[:, None]
    a = acc.transpose(0, 2, 1).reshape(-1, steps) * np.square(step)[:, None]
    band = ratio1[:, None, None] * k1 + ratio2[:, None, None] * k2  # (n·C, p + 1, T)
    band[:, 0] += 1.0
    rhs = x + ratio1[:, None] * (v @ d1) + ratio2[:, None] * (a @ d2)  # x̃ + r₁D₁ᵀẋ̃ + r₂D₂ᵀẍ̃
    try:
        fused = _banded_solve_numpy(band, rhs)
    except FusionError as exc:
        index, channel = divmod(exc.system, channels)
        raise FusionError(
            f"motion fusion failed for window {index}, channel {channel} at index "
            f"({index}, {exc.step}): {exc}; the motion lies far outside any physical range "
            "(check units and magnitudes of the positions and their derivatives)",
            system=index,
            step=exc.step,
        ) from exc
    fused_vel = (fused @ d1.T) / step[:, None]  # D₁x̂ / Δt

    def rows(arr: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:  # (n·C, T) -> (n, T, C)
        return np.ascontiguousarray(arr.reshape(n, channels, steps).transpose(0, 2, 1))

    return rows(fused), rows(fused_vel), np.ascontiguousarray(smoothed[..., 2 * channels :])
