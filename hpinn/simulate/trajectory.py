"""Sixth-order polynomial tip trajectories from the bank toe B to the end point C (Eq. 16).

The paper's Eq. 16 describes the path of the dipper teeth by two sixth-order polynomials of
time, s_x(t) = Σ_{k=0}^{6} a_k t^k and s_y(t) = Σ_{k=0}^{6} b_k t^k (m), on a cycle of
duration T (s). Seven coefficients per axis are fixed here by seven conditions, written in the
normalised time τ = t/T ∈ [0, 1] (p(τ) = Σ c_k τ^k, so a_k = c_k / T^k):

* start at the toe at rest:   p(0) = B,   p′(0) = 0,   p″(0) = 0;
* leave the pile at C:        p(1) = C,   p′(1) = T v_C,   p″(1) = 0;
* pass a via point:           p(τ_m) = M.

Six end conditions and one via point are the least that fix a sextic; the via point M sets how
far the cut bows into the pile. Starting with zero velocity *and* acceleration makes the
motors take up the load smoothly; the exit velocity v_C (m/s) lets the dipper swing out of the
bank rather than stop in it. The conditions are linear in the coefficients: c_0 = B, c_1 =
c_2 = 0 and a 4×4 solve gives c_3…c_6; it is regular for every τ_m ∈ (0, 1) because the only
sextic with a triple zero at both ends, τ³(1 − τ)³, is non-zero inside.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["TipTrajectory", "fit_sextic"]


@dataclass(frozen=True)
class TipTrajectory:
    """A batch of sixth-order polynomial tip paths (Eq. 16).

    Attributes:
        coefficients: ``(B, 2, 7)`` coefficients c_k of p(τ) = Σ c_k τ^k (m), axis 0 = x,
            axis 1 = y, in increasing powers of τ = t / duration.
        duration: T, the cycle's duration (s).
    """

    coefficients: Tensor
    duration: float

    def position(self, t: Tensor) -> Tensor:
        """Tip position p(t) (m), ``(B, T, 2)``, at times ``t`` (s) of shape ``(B, T)``.

        Horner's scheme in τ = t / T; differentiable in ``t`` (the simulator takes the
        velocities and accelerations by automatic differentiation).
        """
        tau = (t / self.duration).unsqueeze(-1)  # (B, T, 1)
        c = self.coefficients.transpose(1, 2).unsqueeze(1)  # (B, 1, 7, 2)
        out = c[..., 6, :].expand(*tau.shape[:-1], 2)
        for k in range(5, -1, -1):
            out = out * tau + c[..., k, :]
        return out

    def time_coefficients(self) -> Tensor:
        """The coefficients a_k, b_k of Eq. 16 in powers of t: ``(B, 2, 7)``, units m/s^k."""
        powers = torch.arange(7, dtype=self.coefficients.dtype)
        return self.coefficients / self.duration**powers


def fit_sextic(
    start: Tensor,
    end: Tensor,
    end_velocity: Tensor,
    via: Tensor,
    via_time: Tensor,
    duration: float,
) -> TipTrajectory:
    """Fit the sextics of the module docstring.

    Args:
        start: B (m), ``(B, 2)``; the path starts there at rest with zero acceleration.
        end: C (m), ``(B, 2)``.
        end_velocity: v_C (m/s), ``(B, 2)``; the acceleration at C is zero.
        via: M (m), ``(B, 2)``, reached at τ = ``via_time``.
        via_time: τ_m ∈ (0, 1), ``(B,)``.
        duration: T (s).

    Returns:
        The `TipTrajectory` (float64 if the inputs are).
    """
    if not duration > 0:
        raise ValueError(f"fit_sextic: duration must be > 0 s, got {duration}")
    if bool(((via_time <= 0) | (via_time >= 1)).any()):
        raise ValueError("fit_sextic: via_time must lie inside (0, 1)")
    n = start.shape[0]
    dtype = start.dtype
    k = torch.arange(3, 7, dtype=dtype)  # powers 3..6
    rows = torch.stack(
        [
            torch.ones(4, dtype=dtype),  # p(1)
            k,  # p'(1)
            k * (k - 1),  # p''(1)
        ]
    ).expand(n, 3, 4)
    via_row = via_time.unsqueeze(-1) ** k  # (B, 4)
    matrix = torch.cat([rows, via_row.unsqueeze(1)], dim=1)  # (B, 4, 4)
    rhs = torch.stack(
        [end - start, duration * end_velocity, torch.zeros_like(start), via - start], dim=1
    )  # (B, 4, 2)
    upper = torch.linalg.solve(matrix, rhs)  # (B, 4, 2): c_3..c_6
    zeros = torch.zeros_like(start)
    coeffs = torch.cat([start.unsqueeze(1), zeros.unsqueeze(1), zeros.unsqueeze(1), upper], 1)
    return TipTrajectory(coefficients=coeffs.transpose(1, 2).contiguous(), duration=duration)
