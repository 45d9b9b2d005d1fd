"""Central finite-difference (optionally Savitzky–Golay filtered) numerical differentiator.

One module (over 400 lines): the stencils and the three ways of applying them (convolution,
shifted-slice taps, dense operator for short series) are one operator.

The paper's "central finite difference filter-based numerical differentiator" (Section 3): time
derivatives of sampled series, used for dT/dt in the energy loss and for the joint velocities
and accelerations of datasets that lack them (conventions §4).

Every stencil is a local polynomial fit evaluated at the sample (a Savitzky–Golay row):
a polynomial of degree p fitted by least squares to a window of samples x_{s}, …, x_{s+W−1}
at uniform spacing Δt (s) is differentiated k times at the sample's position, so every stencil
is exact on polynomials of degree ≤ p, ends included. Two modes:

* ``smooth_window=None`` (plain finite differences, no smoothing):
    - 1st derivative: interior ẋ_i = (x_{i+1} − x_{i−1}) / (2Δt); ends
      ẋ_0 = (−3x_0 + 4x_1 − x_2)/(2Δt), ẋ_{N−1} = (3x_{N−1} − 4x_{N−2} + x_{N−3})/(2Δt).
    - 2nd derivative: interior ẍ_i = (x_{i+1} − 2x_i + x_{i−1}) / Δt²; ends
      ẍ_0 = (2x_0 − 5x_1 + 4x_2 − x_3)/Δt² (and its mirror).
  All are second-order accurate (error O(Δt²)) and exact on quadratics. At least 3 samples
  (1st derivative) or 4 (2nd) are needed.
* ``smooth_window=W`` (odd): Savitzky–Golay filter of degree ``smooth_polyorder`` (p, default
  3, at least max(2, order)) on W-sample windows; interior samples use the centred window, the
  first and last (W − 1)/2 samples use the first and last full window (SciPy's ``"interp"``
  mode). Exact on polynomials of degree ≤ p; attenuates noise at frequencies above about
  (p + 1)/(W Δt). At least W samples are needed.

Variable-length sequences: pass ``mask`` (True on each sequence's real prefix, False on the end
padding); each sequence then gets the one-sided end stencils at its own last real sample, and
the padding's derivatives are 0.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from hpinn.physics._tensor import numpy_path

__all__ = ["Derivatives", "derivatives", "differentiate", "smooth", "stencil_table"]


class Derivatives(NamedTuple):
    """First and second time derivatives, each of the input's shape (units of x per s, per s²)."""

    first: Tensor
    second: Tensor


class _Stencils(NamedTuple):
    table: Tensor  # (2h + 1, W) float64: h left-end rows, the interior row, h right-end rows
    half: int  # h: number of samples at each end that use an end stencil
    interior_width: int  # 2h + 1
    end_width: int  # window of the end stencils
    width: int  # W = max(interior_width, end_width)


def _fit_row(window: int, degree: int, order: int, at: float) -> list[float]:
    """Row r with Σ_m r_m x_m = d^k/dt^k of the degree-p least-squares fit at ``at`` (Δt = 1)."""
    pos = torch.arange(window, dtype=torch.float64)
    vander = torch.stack([pos**n for n in range(degree + 1)], dim=1)  # (W, p + 1)
    pinv = torch.linalg.pinv(vander)  # (p + 1, W): coefficients of the fit
    weights = torch.tensor(
        [
            0.0 if n < order else math.factorial(n) / math.factorial(n - order) * at ** (n - order)
            for n in range(degree + 1)
        ],
        dtype=torch.float64,
    )
    return [float(v) for v in weights @ pinv]


@lru_cache(maxsize=64)
def _stencils(order: int, smooth_window: int | None, polyorder: int) -> _Stencils:
    # cached tensors must be ordinary ones even when first built under inference_mode, or a
    # later autograd pass that saves them for backward would fail
    with torch.inference_mode(False):
        return _build_stencils(order, smooth_window, polyorder)


def _build_stencils(order: int, smooth_window: int | None, polyorder: int) -> _Stencils:
    if smooth_window is None:
        half, interior_width = 1, 3
        interior_degree = 2
        end_width, end_degree = (3, 2) if order == 1 else (4, 3)
    else:
        half, interior_width = (smooth_window - 1) // 2, smooth_window
        interior_degree = end_degree = polyorder
        end_width = smooth_window
    width = max(interior_width, end_width)
    rows: list[list[float]] = []
    for j in range(half):  # left end: window [0, end_width), sample j
        rows.append(_fit_row(end_width, end_degree, order, float(j)))
    rows.append(_fit_row(interior_width, interior_degree, order, float(half)))
    for j in range(end_width - half, end_width):  # right end: window [L − end_width, L)
        rows.append(_fit_row(end_width, end_degree, order, float(j)))
    table = torch.zeros(2 * half + 1, width, dtype=torch.float64)
    for i, row in enumerate(rows):
        table[i, : len(row)] = torch.tensor(row, dtype=torch.float64)
    return _Stencils(table, half, interior_width, end_width, width)


def stencil_table(
    order: int, smooth_window: int | None = None, smooth_polyorder: int = 3
) -> Tensor:
    """The stencil rows (in units of Δt^−order) used by :func:`differentiate`, ``(2h + 1, W)``.

    Rows: the h left-end stencils (samples 0 … h−1, window starting at sample 0), the interior
    stencil (window centred on the sample), and the h right-end stencils (window ending at the
    last sample). For documentation and tests.
    """
    _check_options(order, smooth_window, smooth_polyorder)
    return _stencils(order, smooth_window, smooth_polyorder).table.clone()


def _check_options(order: int, smooth_window: int | None, smooth_polyorder: int) -> None:
    if order not in (0, 1, 2) or (order == 0 and smooth_window is None):
        raise ValueError(f"differentiate: order must be 1 or 2, got {order!r}")
    if smooth_window is not None:
        if smooth_window < 3 or smooth_window % 2 == 0:
            raise ValueError(
                f"differentiate: smooth_window must be an odd integer >= 3, got {smooth_window!r}"
            )
        if not (2 <= smooth_polyorder < smooth_window):
            raise ValueError(
                "differentiate: smooth_polyorder must satisfy max(2, order) <= smooth_polyorder "
                f"< smooth_window, got smooth_polyorder={smooth_polyorder!r}, "
                f"smooth_window={smooth_window!r}"
            )


def differentiate(
    x: Tensor,
    dt: float | Tensor,
    *,
    dim: int,
    order: int = 1,
    smooth_window: int | None = None,
    smooth_polyorder: int = 3,
    mask: Tensor | None = None,
) -> Tensor:
    """Time derivative d^k x / dt^k of uniformly sampled series along ``dim`` (module docstring).

    Args:
        x: samples, any shape; time runs along ``dim``.
        dt: Δt (s): a float, a 0-d tensor, or one interval per sequence as a tensor of shape
            ``x.shape[:dim]``.
        dim: the time dimension.
        order: k, 1 or 2.
        smooth_window: None for plain second-order finite differences, or an odd
            Savitzky–Golay window length W (samples).
        smooth_polyorder: p, the Savitzky–Golay polynomial degree (only with ``smooth_window``).
        mask: optional bool tensor of shape ``x.shape[:dim + 1]``, True on each sequence's real
            prefix; end stencils are applied at each sequence's last real sample and padded
            samples get 0.

    Returns:
        The derivative (units of x per s^k), same shape and dtype as ``x``.

    Raises:
        ValueError: bad options, a ``dt`` or ``mask`` of the wrong shape, a mask that is not a
            prefix, or a sequence shorter than the stencil needs.
    """
    if order not in (1, 2):
        raise ValueError(f"differentiate: order must be 1 or 2, got {order!r}")
    return _apply_stencils(x, dt, dim, order, smooth_window, smooth_polyorder, mask)


def smooth(
    x: Tensor,
    *,
    dim: int,
    window: int,
    polyorder: int = 3,
    mask: Tensor | None = None,
) -> Tensor:
    """Savitzky–Golay smoothing of uniformly sampled series along ``dim`` (the 0-th derivative).

    Each sample is replaced by the value at that sample of the degree-p least-squares
    polynomial fitted to the W-sample window centred on it (the first and last (W − 1)/2
    samples use the first and last full window), so the filter is exact on polynomials of
    degree ≤ p and, for white noise of variance σ², leaves an interior variance of
    σ² · 3(3h² + 3h − 1) / ((2h − 1)(2h + 1)(2h + 3)) for p = 3 and W = 2h + 1 (Savitzky &
    Golay 1964; Press et al., *Numerical Recipes*, §14.9). The smoothed series has the units of
    ``x``; the filter does not depend on Δt.

    Args:
        x: samples, any shape; time runs along ``dim``.
        dim: the time dimension.
        window: W, an odd window length ≥ 3 (samples).
        polyorder: p, 2 ≤ p < W.
        mask: optional bool tensor of shape ``x.shape[:dim + 1]``, True on each sequence's real
            prefix; each sequence uses its own last real sample for its end windows, and
            padded samples are returned unchanged.

    Raises:
        ValueError: as :func:`differentiate`, naming the offending option or sequence.
    """
    _check_options(0, window, polyorder)
    out = _apply_stencils(x, 1.0, dim, 0, window, polyorder, mask)
    if mask is None:
        return out
    keep = mask.reshape(*mask.shape, *([1] * (x.ndim - mask.ndim)))
    return torch.where(keep, out, x)


def _apply_stencils(
    x: Tensor,
    dt: float | Tensor,
    dim: int,
    order: int,
    smooth_window: int | None,
    smooth_polyorder: int,
    mask: Tensor | None,
) -> Tensor:
    """Shared body of :func:`differentiate` and :func:`smooth` (order 0 needs a window)."""
    _check_options(order, smooth_window, smooth_polyorder)
    if not x.is_floating_point():
        raise ValueError(f"differentiate: x must be a floating tensor, got {x.dtype}")
    ndim = x.ndim
    if not -ndim <= dim < ndim:
        raise ValueError(
            f"differentiate: dim={dim} is out of range for x of shape {tuple(x.shape)}"
        )
    dim = dim % ndim
    lead, steps, trail = tuple(x.shape[:dim]), int(x.shape[dim]), tuple(x.shape[dim + 1 :])
    n_lead = math.prod(lead)
    n_trail = math.prod(trail)
    st = _stencils(order, smooth_window, smooth_polyorder)
    device = x.device

    need = max(st.interior_width, st.end_width)
    # Lengths of the real prefixes, (n_lead,).
    if mask is None:
        if steps < need:
            raise ValueError(
                f"differentiate: sequence 0 has {steps} samples but this "
                f"stencil (order={order}, smooth_window={smooth_window}) needs at least {need}"
            )
        lengths = None
    else:
        if tuple(mask.shape) != (*lead, steps) or mask.dtype != torch.bool:
            raise ValueError(
                f"differentiate: mask must be a bool tensor of shape {(*lead, steps)} "
                f"(x.shape[:dim + 1]), got {mask.dtype} {tuple(mask.shape)}"
            )
        flat_mask = mask.reshape(n_lead, steps)
        lengths = flat_mask.sum(dim=1)
        prefix = torch.arange(steps, device=device) < lengths.unsqueeze(1)
        if not bool(torch.equal(prefix, flat_mask)):
            raise ValueError(
                "differentiate: mask must be True on a prefix of each sequence and False on the "
                "end padding only; cut or reorder the sequences first"
            )
        short = lengths < need
        if bool(short.any()):
            bad = int(torch.nonzero(short)[0, 0])
            raise ValueError(
                f"differentiate: sequence {bad} has {int(lengths[bad])} samples but this "
                f"stencil (order={order}, smooth_window={smooth_window}) needs at least {need}"
            )

    # Sequences of one length share every stencil position: one conv1d for the interior and
    # two small products for the ends per distinct length (cost O(T·W), no (T, W) gather).
    # Series of at most _DENSE_STEPS samples instead take one product with the operator as a
    # dense (T, T) matrix (cached; the same stencils in fewer and cheaper calls).
    xf = x.reshape(n_lead, steps, n_trail)
    distinct = [steps] if lengths is None else torch.unique(lengths).tolist()

    if distinct == [steps] and st.width <= _TAPS_WIDTH and order and _numpy_dt(x, dt, lead):
        # a short series without a graph (e.g. ṁ_t of one window): the taps in NumPy
        return torch.from_numpy(_apply_taps_numpy(x.numpy().reshape(n_lead, steps, n_trail),
                                                  dt, order, st).reshape(x.shape))  # fmt: skip

    def apply(seq: Tensor) -> Tensor:  # one length; the choice depends on that length only
        length = seq.shape[1]
        if st.width <= _TAPS_WIDTH:
            return _apply_taps(seq, st)
        if length <= _DENSE_STEPS:
            dense = _dense_operator(order, smooth_window, smooth_polyorder, length, x.dtype,
                                    device)  # fmt: skip
            return torch.matmul(dense, seq)
        return _apply_to_length(seq, st.table.to(dtype=x.dtype, device=device), st)

    if distinct == [steps]:
        out = apply(xf)
    else:
        assert lengths is not None  # several lengths: a mask was given
        out = torch.zeros_like(xf)
        for length in distinct:
            rows = torch.nonzero(lengths == length).squeeze(1)
            out[rows, :length] = apply(xf[rows, :length])

    if order == 0:  # smoothing: nothing to divide
        return out.reshape(x.shape)
    # Divide by Δt^k.
    dt_t = torch.as_tensor(dt, dtype=x.dtype, device=device)
    if dt_t.ndim == 0:
        scale = dt_t**order
        out = out / scale
    elif tuple(dt_t.shape) == lead:
        out = out / (dt_t.reshape(n_lead, 1, 1) ** order)
    else:
        raise ValueError(
            f"differentiate: dt must be a scalar or have shape {lead} (x.shape[:dim]), "
            f"got {tuple(dt_t.shape)}"
        )
    return out.reshape(x.shape)


#: Longest series that :func:`_apply_stencils` differentiates by its dense (T, T) operator:
#: one matrix product, cheaper than the stencil calls for a few short series (the choice
#: depends on the length only, so a series' result never depends on the rest of the batch).
_DENSE_STEPS = 128


@lru_cache(maxsize=64)
def _dense_operator(
    order: int,
    smooth_window: int | None,
    polyorder: int,
    steps: int,
    dtype: torch.dtype,
    device: torch.device,
) -> Tensor:
    """The stencil operator of one length as a dense ``(steps, steps)`` matrix (Δt = 1):
    column j is the operator applied to the unit series e_j."""
    with torch.inference_mode(False):  # cached: an ordinary tensor even under inference_mode
        st = _stencils(order, smooth_window, polyorder)
        unit = torch.eye(steps, dtype=torch.float64).unsqueeze(-1)  # (steps, L, 1): e_j rows
        columns = _apply_to_length(unit, st.table, st)[..., 0]  # row j = S e_j
        return columns.T.contiguous().to(dtype=dtype, device=device)


#: Widest stencil (plain finite differences: 3 or 4 samples) applied by :func:`_apply_taps`.
_TAPS_WIDTH = 4


@lru_cache(maxsize=64)
def _taps(
    st: _Stencils, dtype: torch.dtype, device: torch.device
) -> tuple[tuple[float, ...], Tensor]:
    """The interior stencil's weights as floats and the end rows ``(2h, end_width)`` in
    ``dtype`` on ``device`` (cached: no conversion per call)."""
    h, iw, ew = st.half, st.interior_width, st.end_width
    with torch.inference_mode(False):  # cached: an ordinary tensor even under inference_mode
        ends = torch.cat([st.table[:h, :ew], st.table[h + 1 :, :ew]]).to(dtype=dtype, device=device)
    return tuple(float(c) for c in st.table[h, :iw]), ends


def _apply_taps(seq: Tensor, st: _Stencils) -> Tensor:
    """A short stencil on ``(n, L, C)`` in place along L: the interior as a weighted sum of
    shifted slices (one elementwise product per tap), the ends as two small products."""
    weights, ends = _taps(st, seq.dtype, seq.device)
    length = seq.shape[1]
    h, iw, ew = st.half, st.interior_width, st.end_width
    span = length - iw + 1  # interior positions h … L−1−h
    interior: Tensor | None = None
    for w, c in enumerate(weights):
        if c == 0.0:
            continue
        term = seq[:, w : w + span] * c
        interior = term if interior is None else interior + term
    assert interior is not None  # a stencil has a non-zero weight
    left = torch.matmul(ends[:h], seq[:, :ew])  # (n, h, C), window [0, ew)
    right = torch.matmul(ends[h:], seq[:, length - ew :])  # window [L − ew, L)
    return torch.cat([left, interior, right], dim=1)


def _numpy_dt(x: Tensor, dt: float | Tensor, lead: tuple[int, ...]) -> bool:
    """Whether :func:`_apply_taps_numpy` may take ``x``: `numpy_path`, and ``dt`` a float or
    a CPU tensor of x's dtype, a scalar or one interval per sequence (shape ``lead``)."""
    if isinstance(dt, Tensor):
        shape_ok = dt.ndim == 0 or tuple(dt.shape) == lead
        return shape_ok and dt.dtype == x.dtype and numpy_path(x, dt)
    return isinstance(dt, float | int) and numpy_path(x)


def _apply_taps_numpy(
    seq: npt.NDArray[np.floating], dt: float | Tensor, order: int, st: _Stencils
) -> npt.NDArray[np.floating]:
    """:func:`_apply_taps` and the division by Δt^k of :func:`_apply_stencils` on a NumPy
    array ``(n, L, C)`` of one length (the same products and sums, in the same order and
    dtype; ``tests/physics/test_differentiate.py`` compares the two)."""
    weights, ends_t = _taps(st, torch.float64 if seq.dtype == np.float64 else torch.float32,
                            torch.device("cpu"))  # fmt: skip
    ends = ends_t.numpy()
    length = seq.shape[1]
    h, iw, ew = st.half, st.interior_width, st.end_width
    span = length - iw + 1
    out = np.empty_like(seq)
    interior = out[:, h : h + span]
    first = True
    for w, c in enumerate(weights):
        if c == 0.0:
            continue
        if first:
            np.multiply(seq[:, w : w + span], c, out=interior)
            first = False
        else:
            interior += seq[:, w : w + span] * c
    np.matmul(ends[:h], seq[:, :ew], out=out[:, :h])
    np.matmul(ends[h:], seq[:, length - ew :], out=out[:, length - h :])
    scale: npt.NDArray[np.floating] | np.floating
    if isinstance(dt, Tensor):
        step = dt.numpy()
        scale = step**order if step.ndim == 0 else step.reshape(-1, 1, 1) ** order
    else:
        scale = seq.dtype.type(dt) ** order
    out /= scale
    return out


def _apply_to_length(seq: Tensor, table: Tensor, st: _Stencils) -> Tensor:
    """Stencils of ``st`` applied to sequences of one length L, ``(n, L, C) -> (n, L, C)``."""
    n, length, channels = seq.shape
    h, iw, ew = st.half, st.interior_width, st.end_width
    flat = seq.permute(0, 2, 1).reshape(n * channels, 1, length)  # (nC, 1, L)
    interior = torch.nn.functional.conv1d(flat, table[h, :iw].view(1, 1, iw)).squeeze(1)
    parts = [interior]  # positions h … L−1−h
    if h:
        left = flat[:, 0, :ew] @ table[:h, :ew].T  # positions 0 … h−1, window [0, ew)
        right = flat[:, 0, length - ew :] @ table[h + 1 :, :ew].T  # window [L − ew, L)
        parts = [left, interior, right]
    out = torch.cat(parts, dim=1)  # (nC, L)
    return out.view(n, channels, length).permute(0, 2, 1)


def derivatives(
    x: Tensor,
    dt: float | Tensor,
    *,
    dim: int,
    smooth_window: int | None = None,
    smooth_polyorder: int = 3,
    mask: Tensor | None = None,
) -> Derivatives:
    """First and second derivatives of ``x`` along ``dim`` (see :func:`differentiate`)."""
    first = differentiate(
        x,
        dt,
        dim=dim,
        order=1,
        smooth_window=smooth_window,
        smooth_polyorder=smooth_polyorder,
        mask=mask,
    )
    second = differentiate(
        x,
        dt,
        dim=dim,
        order=2,
        smooth_window=smooth_window,
        smooth_polyorder=smooth_polyorder,
        mask=mask,
    )
    return Derivatives(first=first, second=second)
