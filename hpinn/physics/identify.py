"""Identification of the shovel's rigid-body parameters from the samples out of the pile.

Out of the pile (depth d = 0) the teeth touch no material: F_t = F_n = 0 and the measured motor
forces are the rigid-body dynamics alone (conventions §2, Eq. 17). Before the dipper first
enters the pile of a cycle it is empty (m_t = 0); after it leaves the pile (or between two
entries) it carries a load that stays constant while d = 0 (material joins only in the pile,
ṁ_t = 0), so every such *loaded segment* has one unknown constant m_t.

Linear in the masses. With q = [ψ, r], the inverse dynamics (:mod:`hpinn.physics.dynamics`)
are Q = m_b Y_b(q, q̇, q̈) + m_d Y_d(q, q̇, q̈), with the regressors (∂Q/∂m_b, ∂Q/∂m_d)

    Y_b = [(r² − L_b r + L_b²/3) ψ̈ + (2r − L_b) ṙ ψ̇ + g sin ψ (r − L_b/2),
           r̈ − ½ (2r − L_b) ψ̇² − g cos ψ]
    Y_d = [(r² + L_d r + L_d²/3) ψ̈ + (2r + L_d) ṙ ψ̇ + g sin ψ (r + L_d/2),
           r̈ − ½ (2r + L_d) ψ̇² − g cos ψ]

(Q_ψ in N·m, Q_r in N; m_b handle mass, kg; m_d = m_0 + m_t dipper and load, kg; L_b, L_d
handle and dipper length, m; g gravity, m/s²). The measured side is the motors' generalised
force Q_M = [F_r r (n·e), (u·e) F_r + F_h] (F_r hoist, F_h crowd, N), whose rope direction
e = (S − r u)/|S − r u| depends non-linearly on the sheave S = (S_x, S_y) (m).

Base parameters (robot dynamic identification: Khalil & Dombre, *Modeling, Identification and
Control of Robots*, 2002, ch. 12; Gautier & Khalil 1990). Without the lengths, the equations of
a constant-load segment are linear in three combinations only,

    π₁ = m_b + m_d (kg),  π₂ = m_d L_d − m_b L_b (kg·m),  π₃ = (m_b L_b² + m_d L_d²)/3 (kg·m²)
    Q_ψ = π₁ (r² ψ̈ + 2 r ṙ ψ̇ + g r sin ψ) + π₂ (r ψ̈ + ṙ ψ̇ + ½ g sin ψ) + π₃ ψ̈
    Q_r = π₁ (r̈ − r ψ̇² − g cos ψ) − ½ π₂ ψ̇²

so the four numbers m_b, L_b, m_0, L_d are identifiable only in these combinations (a
one-parameter family of shovels moves the same). With the lengths known (geometry is measured
far more easily than masses), π₁ and π₂ give m_b and m_0, and π₃ is a check of the lengths.

Procedure (:func:`identify_shovel`): fuse the noisy motion (:func:`hpinn.physics.fusion.
fuse_motion`), pick the out-of-pile samples, and for a sheave S solve the weighted linear
least squares  min ‖W (F − G(S)⁻¹ A θ)‖²  in θ = [m_b, m_0, m_d,1 … m_d,K] (empty samples on
m_0's column, loaded segment k on its own m_d,k column), with F = [F_r, F_h] the measured
motor forces, G(S) = [[r n·e, 0], [u·e, 1]] the map Q_M = G F of Eq. 17 and W dividing each
force by its RMS. The residual is taken on the forces, not on Q_M: Q_M(S) multiplies the noisy
F_r by the rope's lever, so a sheave that shortens the lever would shrink the noise with it
(with ±5 % force noise that bias moved the sheave by 0.8 m and m_0 by 8 %).
The sheave is found by variable projection: a 2-D grid around the believed S, then
Gauss-Newton (Levenberg-Marquardt) on the projected residual. Standard errors come from
σ² (JᵀJ)⁻¹ of the full Jacobian (θ and S); they ignore the time correlation the fusion leaves
in the residuals, so they are optimistic (a lower bound).

Drive friction (``IdentificationConfig(drive_friction=True)``; off by default). Out of the pile
the drives still carry their gear-train friction (:mod:`hpinn.physics.friction`): the motor
delivers F = F_load + F_f with, per drive j ∈ {hoist, crowd},

    F_f,j = tanh(v_j / v_s) (F_c,j + μ_j |F_load,j|) + b_j v_j                          (N)

(v_j the drive speed, :func:`hpinn.physics.friction.drive_speeds`, m/s; F_c,j N, μ_j
dimensionless, b_j N·s/m; v_s m/s). F_c,j and b_j enter linearly, so their columns
[tanh(v_j/v_s), v_j] join the mass columns (on force j's row only). The load part is linear
in μ_j once |F_load,j| is known; it is linearised at the previous pass's fitted load-side
force, |F_load,j| ≈ |F̂_load,j| = |(G(S)⁻¹ A θ_masses)_j| (a fixed point: the first pass has
no μ column, every later pass refits with |F̂_load| of the one before). The noisy measured
force is never used as that regressor: its noise, proportional to |F| (conventions §4), would
sit on both sides of the regression and bias μ. Source: the friction columns of robot
dynamic identification (Coulomb + viscous joint friction as extra base parameters, Khalil &
Dombre 2002, §12.3; Gautier & Khalil 1990); the load-dependent term linearised about the
fitted torque as in gear-friction identification (B. Armstrong-Hélouvry, *Control of
machines with friction*, 1991).

Sensor lag (``IdentificationConfig(sensor_lag=τ)``, τ in s; 0 by default). Where the measured
forces are a first-order lag of the delivered ones, τ ẏ + y = F with y_0 = F_0 (the
first-order instrument; integrated exactly for a piecewise-linear input by the library's
:func:`hpinn.physics.sensor.first_order_lag`, the filter the models' learned lag uses too;
the simulator's `hpinn.simulate.field.first_order_lag` is the backward-Euler step of the same
equation, y_k = y_{k−1} + Δt/(τ + Δt)(F_k − y_{k−1}), whose pole 1/(1 + Δt/τ) is the exact
filter's e^{−Δt/τ'} at τ' = Δt / ln(1 + Δt/τ): 0.247 s for τ = 0.2 s, Δt = 0.1 s),
the regression is still linear in θ: each force-space column is lagged along its cycle the
same way (the lag is linear and time-invariant), y = lag(G⁻¹ A) θ + lag(F_f columns) θ_f. The
columns are known only out of the pile, so the samples whose lag still remembers the pile
(the lagged indicator of the in-pile samples above ``lag_contamination``) are left out. τ is
given, not searched (a sensor's filter time constant is usually known).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import torch
from torch import Tensor

from hpinn.physics.config import ShovelConfig
from hpinn.physics.friction import drive_speeds
from hpinn.physics.fusion import fuse_motion
from hpinn.physics.kinematics import handle_direction, handle_normal, rope_direction
from hpinn.physics.sensor import first_order_lag
from hpinn.types import SequenceBatch

__all__ = [
    "BaseParameters",
    "FrictionEstimate",
    "IdentificationConfig",
    "IdentificationError",
    "IdentificationResult",
    "ParameterEstimate",
    "RigidBodyRegressors",
    "Segments",
    "base_regressors",
    "find_estimate",
    "identify_shovel",
    "lag_free_depth",
    "out_of_pile_segments",
    "rigid_body_regressors",
]


class IdentificationError(ValueError):
    """The data cannot be used for identification at all (no motor forces, no sample out of
    the pile); the message says what the data lacks."""


@dataclass(frozen=True)
class IdentificationConfig:
    """Settings of :func:`identify_shovel`.

    Attributes:
        depth_tolerance: a sample is out of the pile where d ≤ this (m; 0: exactly 0).
        motion_smoothing: window of the motion fusion (s), as the models' option of the same
            name; 0 uses q, q̇, q̈ as given.
        identify_sheave: search S (else it stays the believed one).
        sheave_search: half-width of the sheave grid, a fraction of the reach L_b + L_d.
        sheave_grid: grid points per axis (odd).
        max_iterations: Gauss-Newton steps on S.
        loaded_segments: also use the out-of-pile samples with a load (one unknown m_t each).
        min_segment_samples: shortest loaded segment used (samples).
        min_empty_samples: fewest empty-dipper samples for m_0 to count as identified.
        max_condition: largest condition number (column-scaled regressor) still well posed.
        max_relative_error: a mass is identified when its standard error is below this
            fraction of its value.
        max_sheave_error: a sheave coordinate is identified when its standard error is below
            this fraction of the reach L_b + L_d.
        relative_noise: the force noise is proportional to the force (conventions §4: x(1 + ε)):
            after a first fit each sample is weighted by 1/|F̂|, F̂ the fitted force (floored
            at 10 % of the RMS), and the fit is repeated. False: one fit, uniform weights.
        drive_friction: also fit a drive friction per drive, tanh(v/v_s)(F_c + μ|F|) + b v
            (module docstring; off by default: the rigid body alone, as before).
        friction_speed: v_s (m/s) of the friction's smooth sign; None (the default) picks it
            from ``friction_speeds``: the one whose fit at the believed sheave leaves the
            smallest force residual (the fit is sensitive to it: on the field scenario's
            friction, v_s = 0.05 m/s, a fixed 0.02 m/s moved the sheave by metres).
        friction_speeds: the candidates for v_s (m/s) when ``friction_speed`` is None.
        friction_passes: passes of the fixed point of the load-proportional term (≥ 2: the
            first fits F_c and b only).
        sensor_lag: τ (s) of a first-order lag of the measured forces, modelled in the
            regression (module docstring; 0: none, as before).
        lag_contamination: with a lag, a sample out of the pile is used only where the lagged
            in-pile indicator is below this (the pile's forces, not modelled, have decayed).
    """

    depth_tolerance: float = 0.0
    motion_smoothing: float = 2.0
    identify_sheave: bool = True
    sheave_search: float = 0.1
    sheave_grid: int = 9
    max_iterations: int = 30
    loaded_segments: bool = True
    min_segment_samples: int = 5
    min_empty_samples: int = 30
    max_condition: float = 1e4
    max_relative_error: float = 0.05
    max_sheave_error: float = 0.02
    relative_noise: bool = True
    drive_friction: bool = False
    friction_speed: float | None = None
    friction_speeds: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1, 0.2)
    friction_passes: int = 4
    sensor_lag: float = 0.0
    lag_contamination: float = 0.005

    def __post_init__(self) -> None:
        if self.depth_tolerance < 0 or self.motion_smoothing < 0:
            raise ValueError("IdentificationConfig: depth_tolerance and motion_smoothing >= 0")
        if self.sheave_grid < 1 or self.sheave_grid % 2 == 0:
            raise ValueError(
                f"IdentificationConfig.sheave_grid must be odd, got {self.sheave_grid}"
            )
        if not 0 < self.sheave_search < 1:
            raise ValueError("IdentificationConfig.sheave_search must lie in (0, 1)")
        if not (self.sensor_lag >= 0 and math.isfinite(self.sensor_lag)):
            raise ValueError(
                f"IdentificationConfig.sensor_lag must be >= 0 s, got {self.sensor_lag}"
            )
        if not 0 < self.lag_contamination < 1:
            raise ValueError("IdentificationConfig.lag_contamination must lie in (0, 1)")
        speeds = (self.friction_speed,) if self.friction_speed is not None else self.friction_speeds
        if not speeds or not all(v > 0 for v in speeds) or self.friction_passes < 2:
            raise ValueError(
                "IdentificationConfig: friction_speed must be > 0 and friction_passes >= 2"
            )


class RigidBodyRegressors(NamedTuple):
    """∂Q/∂m_b (``handle``) and ∂Q/∂m_d (``dipper``), each ``(..., 2)`` [m, m/kg·N = m/s²]."""

    handle: Tensor
    dipper: Tensor


class Segments(NamedTuple):
    """Out-of-pile samples: ``label`` ``(B, T)`` long, −1 unused, 0 empty dipper (before the
    first entry), k ≥ 1 the k-th loaded segment; ``loaded`` K, the number of loaded segments."""

    label: Tensor
    loaded: int


class ParameterEstimate(NamedTuple):
    """One identified number: ``value`` and its ``standard_error`` (SI), the ``believed``
    value, and ``identified`` (the data pins it down; else ``value`` is the believed one)."""

    name: str
    value: float
    believed: float
    standard_error: float
    identified: bool


def find_estimate(
    parameters: tuple[ParameterEstimate, ...], name: str, what: str
) -> ParameterEstimate:
    """The estimate called ``name`` among ``parameters`` (``what``: the kind, for the error)."""
    for p in parameters:
        if p.name == name:
            return p
    raise KeyError(f"no identified {what} {name!r}")


class BaseParameters(NamedTuple):
    """π₁ (kg), π₂ (kg·m), π₃ (kg·m²) of the empty dipper fitted without the lengths, their
    standard errors, the condition number of that regression, and π₃ predicted from the
    identified masses and the believed lengths (a check of the lengths)."""

    values: tuple[float, float, float]
    standard_errors: tuple[float, float, float]
    condition_number: float
    pi3_from_lengths: float


class FrictionEstimate(NamedTuple):
    """The identified drive friction (module docstring), each a (hoist, crowd) pair: Coulomb
    F_c (N), load-proportional μ (dimensionless), viscous b (N·s/m), and their standard
    errors in the same order (``standard_errors``: F_c, μ, b, each a pair), and the v_s (m/s)
    of the smooth sign used (``smoothing_speed``)."""

    coulomb: tuple[float, float]
    load: tuple[float, float]
    viscous: tuple[float, float]
    standard_errors: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    smoothing_speed: float


@dataclass(frozen=True)
class IdentificationResult:
    """What :func:`identify_shovel` found.

    Attributes:
        shovel: the believed shovel with every identified number replaced.
        believed: the shovel given.
        parameters: handle_mass, dipper_mass, sheave_x, sheave_y estimates.
        loaded_masses: m_t (kg) of each loaded segment used, ``(K,)``.
        base: the length-free base parameters of the empty dipper (None: too few samples).
        residual_rms: RMS of the measured minus the identified motor forces (hoist, crowd)
            (N, N), over the samples used.
        relative_residual: ‖W r‖ / ‖W F‖ (0: the rigid body explains every sample).
        condition_number: of the column-scaled regressor [A, ∂r/∂S].
        empty_samples, loaded_samples: samples used (empty dipper / loaded segments).
        well_posed: every parameter identified and the condition number below the limit.
        problems: why not, in words (empty when ``well_posed``).
        friction: the identified drive friction (None unless
            ``IdentificationConfig.drive_friction``).
    """

    shovel: ShovelConfig
    believed: ShovelConfig
    parameters: tuple[ParameterEstimate, ...]
    loaded_masses: Tensor
    base: BaseParameters | None
    residual_rms: tuple[float, float]
    relative_residual: float
    condition_number: float
    empty_samples: int
    loaded_samples: int
    well_posed: bool
    problems: tuple[str, ...]
    friction: FrictionEstimate | None = None

    def parameter(self, name: str) -> ParameterEstimate:
        """The estimate called ``name``."""
        return find_estimate(self.parameters, name, "parameter")

    def to_dict(self) -> dict[str, object]:
        """JSON-ready record (for checkpoints and the CLI); an undefined standard error (a
        number not fitted) is None."""

        def finite(x: float) -> float | None:
            return x if math.isfinite(x) else None

        out: dict[str, object] = {
            "believed_shovel": self.believed.to_dict(),
            "identified_shovel": self.shovel.to_dict(),
            "parameters": {
                p.name: {**p._asdict(), "standard_error": finite(p.standard_error)}
                for p in self.parameters
            },
            "loaded_masses": [float(m) for m in self.loaded_masses],
            "base_parameters": None if self.base is None else self.base._asdict(),
            "residual_rms": list(self.residual_rms),
            "relative_residual": self.relative_residual,
            "condition_number": finite(self.condition_number),
            "empty_samples": self.empty_samples,
            "loaded_samples": self.loaded_samples,
            "well_posed": self.well_posed,
            "problems": list(self.problems),
        }
        if self.friction is not None:
            out["drive_friction"] = self.friction._asdict()
        return out


def rigid_body_regressors(
    q: Tensor, qd: Tensor, qdd: Tensor, handle_length: float, dipper_length: float, gravity: float
) -> RigidBodyRegressors:
    """Y_b = ∂Q/∂m_b and Y_d = ∂Q/∂m_d of the constant-load inverse dynamics (module docstring).

    Args:
        q, qd, qdd: ``(..., 2)`` [ψ (rad), r (m)] and their time derivatives.
        handle_length: L_b (m); dipper_length: L_d (m); gravity: g (m/s²).

    Returns:
        :class:`RigidBodyRegressors`, ``(..., 2)`` each: Q = m_b Y_b + m_d Y_d.
    """
    psi, r = q[..., 0], q[..., 1]
    pd, rd = qd[..., 0], qd[..., 1]
    pdd, rdd = qdd[..., 0], qdd[..., 1]
    s, c = torch.sin(psi), torch.cos(psi)

    def column(offset: float, second: float) -> Tensor:  # Y for a rod of first moment `offset`
        q_psi = (r * r + 2 * offset * r + second) * pdd + (2 * r + 2 * offset) * rd * pd
        q_psi = q_psi + gravity * s * (r + offset)
        q_r = rdd - (r + offset) * pd * pd - gravity * c
        return torch.stack([q_psi, q_r], dim=-1)

    L_b, L_d = handle_length, dipper_length
    return RigidBodyRegressors(
        handle=column(-L_b / 2.0, L_b * L_b / 3.0), dipper=column(L_d / 2.0, L_d * L_d / 3.0)
    )


def base_regressors(q: Tensor, qd: Tensor, qdd: Tensor, gravity: float) -> Tensor:
    """Regressor of the base parameters π₁, π₂, π₃ (module docstring), ``(..., 2, 3)``:
    Q = Φ [π₁, π₂, π₃] for a constant load, without any length."""
    psi, r = q[..., 0], q[..., 1]
    pd, rd = qd[..., 0], qd[..., 1]
    pdd, rdd = qdd[..., 0], qdd[..., 1]
    s, c = torch.sin(psi), torch.cos(psi)
    row_psi = torch.stack(
        [r * r * pdd + 2 * r * rd * pd + gravity * r * s, r * pdd + rd * pd + 0.5 * gravity * s,
         pdd], dim=-1,
    )  # fmt: skip
    row_r = torch.stack([rdd - r * pd * pd - gravity * c, -0.5 * pd * pd, torch.zeros_like(r)], -1)
    return torch.stack([row_psi, row_r], dim=-2)


def out_of_pile_segments(
    depth: Tensor, mask: Tensor, *, tolerance: float = 0.0, min_samples: int = 1
) -> Segments:
    """Label the out-of-pile samples of a batch (module docstring).

    Args:
        depth: ``(B, T)`` d (m); mask: ``(B, T)`` bool, real samples.
        tolerance: out of the pile where d ≤ this (m).
        min_samples: loaded segments shorter than this are dropped (−1).
    """
    inside = (depth > tolerance) & mask
    out = (~inside) & mask
    entered = torch.cummax(inside.to(torch.int64), dim=1).values.bool()
    label = torch.full_like(depth, -1, dtype=torch.int64)
    label[out & ~entered] = 0
    loaded = out & entered
    previous = torch.zeros_like(loaded)
    previous[:, 1:] = loaded[:, :-1]
    starts = (loaded & ~previous).reshape(-1)
    ids = torch.cumsum(starts.to(torch.int64), 0).reshape(loaded.shape)
    counts = torch.bincount(ids[loaded], minlength=int(ids.max()) + 1)
    keep = counts >= min_samples
    keep[0] = False  # id 0: no loaded segment started yet
    renumbered = torch.cumsum(keep.to(torch.int64), 0)  # kept segments as 1 … K
    label = torch.where(loaded & keep[ids], renumbered[ids], label)
    return Segments(label=label, loaded=int(keep.sum()))


def _window(duration: float, dt: float, steps: int) -> int | None:
    window = 2 * round(duration / (2.0 * dt)) + 1
    window = min(window, steps if steps % 2 == 1 else steps - 1)
    return window if window >= 5 else None


def _fused(batch: SequenceBatch, duration: float) -> tuple[Tensor, Tensor, Tensor]:
    q, qd, qdd = (t.double() for t in (batch.q, batch.qd, batch.qdd))
    if duration <= 0:
        return q, qd, qdd
    shortest = int(batch.mask.sum(1).min())
    window = _window(duration, float(batch.dt.max()), shortest)
    if window is None:
        return q, qd, qdd
    f = fuse_motion(q, qd, qdd, batch.dt.double(), window=window, mask=batch.mask)
    return f.position, f.velocity, f.acceleration


def _lag(x: Tensor, tau: float, dt: Tensor) -> Tensor:
    """The sensor's first-order lag τ ẏ + y = x along dim 1 of ``x`` ``(B, T, ...)``, ``dt``
    ``(B,)`` (s): the library's exact filter (:func:`hpinn.physics.sensor.first_order_lag`,
    block-vectorised, y_0 = x_0), the trailing dimensions flattened into its channels."""
    b, t = x.shape[:2]
    flat = x.reshape(b, t, -1)
    return first_order_lag(flat, tau, dt).reshape(x.shape)


def lag_free_depth(depth: Tensor, dt: Tensor, config: IdentificationConfig) -> Tensor:
    """``depth`` ``(B, T)`` (m) with every sample whose lagged force still remembers the pile
    set to +∞ (in the pile): the lagged in-pile indicator, with the lag τ =
    ``config.sensor_lag`` and ``dt`` ``(B,)`` (s), is ≥ ``config.lag_contamination`` there
    (module docstring, "Sensor lag"). Unchanged when τ = 0."""
    if config.sensor_lag <= 0:
        return depth
    memory = _lag((depth > config.depth_tolerance).to(depth.dtype), config.sensor_lag, dt)
    return torch.where(memory < config.lag_contamination, depth, depth.new_tensor(math.inf))


def _fill_back(label: Tensor, out: Tensor) -> Tensor:
    """``label`` ``(B, T)`` with each out-of-pile sample (``out``) before a labelled one of
    the same run out of the pile given that label (the samples the lag cut from a segment)."""
    filled = label.clone()
    for k in range(label.shape[1] - 2, -1, -1):
        take = (filled[:, k] < 0) & out[:, k] & out[:, k + 1] & (filled[:, k + 1] >= 0)
        filled[:, k] = torch.where(take, filled[:, k + 1], filled[:, k])
    return filled


class _LagGrid(NamedTuple):
    """The full (B, T) grid a lagged regression needs (module docstring, "Sensor lag")."""

    q: Tensor  # (B, T, 2) fused motion
    qd: Tensor  # (B, T, 2)
    columns: Tensor  # (B, T, 2, 2) [Y_handle, Y_dipper] of Q, zero where the sample is not used
    used: Tensor  # (B, T) bool, the samples of the problem (row-major order)
    known: Tensor  # (B, T) bool, the out-of-pile samples of the used segments (columns known)
    tau: float  # τ (s) of the sensor lag
    dt: Tensor  # (B,) Δt (s)
    assign: Tensor  # (N, P − 1) which mass column the dipper term of a used sample goes to
    masses: tuple[Tensor, Tensor] | None = None  # last pass: m_b (), m_d per sample (B, T)


class _Problem(NamedTuple):
    q: Tensor  # (N, 2) selected samples
    forces: Tensor  # (N, 2) measured [F_r, F_h]
    regressor: Tensor  # (N, 2, P) columns [m_b, m_0, m_d,1..K] of Q
    weights: Tensor  # (N, 2) 1/σ of each measured force (per coordinate, per sample)
    qd: Tensor | None = None  # (N, 2) joint velocities: drive friction columns when given
    friction_speed: float = 0.02  # v_s (m/s)
    load: Tensor | None = None  # (N, 2) |F̂_load| of the last pass: the μ columns when given
    grid: _LagGrid | None = None  # a sensor lag: the columns are lagged on the full grid


def _to_forces(q: Tensor, columns: Tensor, sheave: tuple[float, float]) -> Tensor:
    """G(S)⁻¹ applied to Q-space columns ``(..., 2, P)`` at ``q`` ``(..., 2)``: the force-space
    columns (hoist, crowd), G = [[r n·e, 0], [u·e, 1]] the map from [F_r, F_h] to Q_M
    (Eq. 17)."""
    psi, r = q[..., 0], q[..., 1]
    e = rope_direction(psi, r, sheave[0], sheave[1])
    lever = (r * (handle_normal(psi) * e).sum(-1)).unsqueeze(-1)  # (..., 1)
    along = (handle_direction(psi) * e).sum(-1).unsqueeze(-1)
    hoist = columns[..., 0, :] / lever
    crowd = columns[..., 1, :] - along * hoist
    return torch.stack([hoist, crowd], -2)


def _mass_forces(p: _Problem, sheave: tuple[float, float]) -> Tensor:
    """The unweighted mass columns in force space, (N, 2, P): F_load = G(S)⁻¹ A θ_masses, with
    G = [[r n·e, 0], [u·e, 1]] the map from [F_r, F_h] to Q_M (Eq. 17); with a sensor lag,
    the lagged columns lag(G⁻¹ A)."""
    if p.grid is None:
        return _to_forces(p.q, p.regressor, sheave)
    g = p.grid
    lagged = _lag(_to_forces(g.q, g.columns, sheave), g.tau, g.dt)[g.used]  # (N, 2, 2)
    handle, dipper = lagged[..., :1], lagged[..., 1:]
    return torch.cat([handle, dipper * g.assign.unsqueeze(1)], -1)


def _friction_forces(p: _Problem, sheave: tuple[float, float]) -> Tensor | None:
    """The friction columns in force space, (N, 2, P_f) (module docstring): [F_c,h, F_c,c,
    b_h, b_c] and, once |F̂_load| is known, [μ_h, μ_c]; None without friction."""
    if p.qd is None:
        return None
    g = p.grid
    q, qd, load = (p.q, p.qd, p.load) if g is None else (g.q, g.qd, None)
    v = drive_speeds(q, qd, sheave)
    speed = torch.stack([v.hoist, v.crowd], -1)  # (..., 2)
    sign = torch.tanh(speed / p.friction_speed)
    eye = torch.eye(2, dtype=speed.dtype)  # column j acts on force j only
    cols = [sign.unsqueeze(-1) * eye, speed.unsqueeze(-1) * eye]
    if g is not None and g.masses is not None:  # |F̂_load| on the grid, from the last masses
        m_b, m_d = g.masses
        forces = _to_forces(g.q, g.columns, sheave)  # (B, T, 2, 2)
        load = (forces[..., 0] * m_b + forces[..., 1] * m_d.unsqueeze(-1)).abs()
    if load is not None:
        cols.append((sign * load).unsqueeze(-1) * eye)
    out = torch.cat(cols, -1)
    if g is None:
        return out
    out = torch.where(g.known.unsqueeze(-1).unsqueeze(-1), out, torch.zeros_like(out))
    return _lag(out, g.tau, g.dt)[g.used]


def _design(p: _Problem, sheave: tuple[float, float]) -> Tensor:
    """Weighted regressor of the motor forces, (2N, P [+ P_f]): the mass columns
    (:func:`_mass_forces`) then the friction columns (:func:`_friction_forces`)."""
    cols = _mass_forces(p, sheave)
    friction = _friction_forces(p, sheave)
    if friction is not None:
        cols = torch.cat([cols, friction], -1)
    return (cols * p.weights.unsqueeze(-1)).reshape(-1, cols.shape[-1])


def _target(p: _Problem) -> Tensor:
    return (p.forces * p.weights).reshape(-1)


def _solve(p: _Problem, sheave: tuple[float, float]) -> tuple[Tensor, Tensor]:
    """θ*(S) and the weighted force residual W(F − G(S)⁻¹ A θ*) of the linear problem.

    The residual is taken on the measured motor forces, not on Q_M: Q_M(S) multiplies the
    noisy F_r by the rope lever, and a sheave that shortens the lever would shrink the noise
    with it (a bias of several per cent at ±5 % noise)."""
    a, b = _design(p, sheave), _target(p)
    theta = torch.linalg.lstsq(a, b.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    return theta, b - a @ theta


def _moved(start: tuple[float, float], axes: tuple[int, ...], x: Tensor) -> tuple[float, float]:
    out = list(start)
    for k, axis in enumerate(axes):
        out[axis] = float(x[k])
    return out[0], out[1]


def _search_sheave(p: _Problem, start: tuple[float, float], axes: tuple[int, ...], half: float,
                   grid: int, iterations: int) -> tuple[float, float]:  # fmt: skip
    """Grid then Levenberg-Marquardt on the projected cost ‖r(S)‖² over the free ``axes`` of S
    (variable projection: θ*(S) is solved exactly at every S)."""

    def cost(x: Tensor) -> float:
        return float(_solve(p, _moved(start, axes, x))[1].square().sum())

    offsets = torch.linspace(-half, half, grid, dtype=torch.float64)
    mesh = torch.cartesian_prod(*([offsets] * len(axes))).reshape(-1, len(axes))
    x0 = torch.tensor([start[a] for a in axes], dtype=torch.float64)
    x = min((x0 + d for d in mesh), key=cost)
    h, damping = 1e-4 * half, 1e-3
    for _ in range(iterations):
        r0 = _solve(p, _moved(start, axes, x))[1]
        cols = []
        for k in range(len(axes)):
            e = torch.zeros_like(x)
            e[k] = h
            plus = _solve(p, _moved(start, axes, x + e))[1]
            minus = _solve(p, _moved(start, axes, x - e))[1]
            cols.append((plus - minus) / (2 * h))
        jac = torch.stack(cols, -1)
        jtj, jtr, cost0 = jac.T @ jac, jac.T @ r0, float(r0.square().sum())
        step = torch.zeros_like(x)
        while damping < 1e12:
            step = torch.linalg.solve(jtj + damping * torch.diag(torch.diag(jtj)), -jtr)
            if cost(x + step) < cost0:
                x, damping = x + step, max(damping / 10, 1e-9)
                break
            damping *= 10
        if damping >= 1e12 or float(step.norm()) < 1e-7 * half:
            break
    return _moved(start, axes, x)


def _covariance(p: _Problem, sheave: tuple[float, float], axes: tuple[int, ...],
                residual: Tensor) -> tuple[Tensor, float]:  # fmt: skip
    """σ² (JᵀJ)⁻¹ of the full problem (θ and the free sheave axes) and the condition number
    of J with unit columns."""
    theta = _solve(p, sheave)[0]
    jac = -_design(p, sheave)
    h = 1e-5 * max(1.0, abs(sheave[0]) + abs(sheave[1]))
    cols = []
    for axis in axes:
        plus, minus = list(sheave), list(sheave)
        plus[axis] += h
        minus[axis] -= h
        up = _design(p, (plus[0], plus[1])) @ theta
        down = _design(p, (minus[0], minus[1])) @ theta
        cols.append(-(up - down) / (2 * h))
    if cols:
        jac = torch.cat([jac, torch.stack(cols, -1)], dim=-1)
    norms = jac.norm(dim=0).clamp(min=1e-300)
    sv = torch.linalg.svdvals(jac / norms)
    condition = float(sv[0] / sv[-1]) if float(sv[-1]) > 0 else math.inf
    sigma2 = float(residual.square().sum()) / max(1, jac.shape[0] - jac.shape[1])
    return sigma2 * torch.linalg.pinv(jac.T @ jac), condition


class _Fit(NamedTuple):
    sheave: tuple[float, float]
    theta: Tensor
    residual: Tensor
    errors: Tensor  # standard errors of θ then of the free sheave axes
    condition: float


def _fit(p: _Problem, start: tuple[float, float], axes: tuple[int, ...], cfg: IdentificationConfig,
         reach: float) -> _Fit:  # fmt: skip
    sheave = start
    if axes:
        sheave = _search_sheave(p, start, axes, cfg.sheave_search * reach, cfg.sheave_grid,
                                cfg.max_iterations)  # fmt: skip
    theta, residual = _solve(p, sheave)
    cov, condition = _covariance(p, sheave, axes, residual)
    return _Fit(sheave, theta, residual, cov.diagonal().clamp(min=0).sqrt(), condition)


def identify_shovel(
    batch: SequenceBatch, believed: ShovelConfig, config: IdentificationConfig | None = None
) -> IdentificationResult:
    """Identify m_b, m_0 and the sheave S from the out-of-pile samples (module docstring).

    The lengths L_b, L_d and g are taken from ``believed`` (only their base-parameter
    combinations are identifiable, see :class:`BaseParameters`); so are the sheave's start
    point and every number that is not identified. A sheave coordinate whose standard error
    stays above the limit is held at its believed value and the masses are refitted without
    it (its trade-off with the masses would otherwise spoil them).

    Args:
        batch: cycles with measured motor forces (raw, noisy motion: it is fused here).
        believed: the shovel the user believes.
        config: :class:`IdentificationConfig` (default settings if None).

    Returns:
        :class:`IdentificationResult`; ``well_posed`` False (with ``problems``) when the data
        does not pin every number down.

    Raises:
        IdentificationError: no motor forces, or no usable sample out of the pile.
    """
    cfg = config or IdentificationConfig()
    if batch.motor_forces is None:
        raise IdentificationError(
            "identification needs the measured hoist_force and crowd_force columns"
        )
    q, qd, qdd = _fused(batch, cfg.motion_smoothing)
    depth, dt = batch.depth.double(), batch.dt.double()
    if cfg.sensor_lag > 0:  # the samples whose lagged force still remembers the pile count
        depth = lag_free_depth(depth, dt, cfg)  # as in it (their segments are then cut)
    seg = out_of_pile_segments(depth, batch.mask, tolerance=cfg.depth_tolerance,
                               min_samples=cfg.min_segment_samples)  # fmt: skip
    label = seg.label if cfg.loaded_segments else torch.where(seg.label > 0, -1, seg.label)
    k_seg = seg.loaded if cfg.loaded_segments else 0
    used = label >= 0
    n_empty, n_loaded = int((label == 0).sum()), int((label > 0).sum())
    if n_empty + n_loaded < 3:
        raise IdentificationError(
            f"identification needs samples out of the pile (depth <= {cfg.depth_tolerance} m), "
            f"the data has {n_empty + n_loaded}: give cycles that start or end outside the pile"
        )
    s0 = (float(believed.sheave_x), float(believed.sheave_y))
    L_b, L_d, g = believed.handle_length, believed.dipper_length, believed.gravity
    reg = rigid_body_regressors(q[used], qd[used], qdd[used], L_b, L_d, g)
    lab = label[used]
    cols = [reg.handle]
    has_empty = n_empty > 0
    if has_empty:
        cols.append(reg.dipper * (lab == 0).unsqueeze(-1))
    onehot = torch.nn.functional.one_hot(lab.clamp(min=0), k_seg + 1)[:, 1:].to(q.dtype)
    cols.extend(reg.dipper * onehot[:, k].unsqueeze(-1) for k in range(k_seg))
    forces = batch.motor_forces.double()[used]
    scale = forces.square().mean(0).sqrt().clamp(min=1e-12)
    problem = _Problem(q[used], forces, torch.stack(cols, -1), (1.0 / scale).expand_as(forces),
                       qd[used] if cfg.drive_friction else None)  # fmt: skip
    label_grid = label
    if cfg.sensor_lag > 0:  # every out-of-pile sample enters the lag of the later ones
        out = (batch.depth.double() <= cfg.depth_tolerance) & batch.mask
        label_grid = _fill_back(label, out)
        full = rigid_body_regressors(q, qd, qdd, L_b, L_d, g)
        keep = (label_grid >= 0).unsqueeze(-1).unsqueeze(-1)
        grid_cols = torch.stack([full.handle, full.dipper], -1) * keep
        assign = torch.nn.functional.one_hot(lab.clamp(min=0), k_seg + 1).to(q.dtype)
        assign = assign if has_empty else assign[:, 1:]  # columns [m_0,] m_d,1 … m_d,K
        problem = problem._replace(
            qd=qd[used] if cfg.drive_friction else None,
            grid=_LagGrid(q, qd, grid_cols, used, label_grid >= 0, cfg.sensor_lag, dt, assign),
        )
    reach = L_b + L_d
    limit = cfg.max_sheave_error * reach
    axes: tuple[int, ...] = ()
    n_mass = len(cols)

    def with_load(pr: _Problem, theta: Tensor, sheave: tuple[float, float]) -> _Problem:
        """``pr`` with the load part's regressor |F̂_load| of the masses in ``theta``."""
        if pr.grid is None:
            return pr._replace(load=(_mass_forces(pr, sheave) @ theta[:n_mass]).abs())
        lg = label_grid
        col = torch.where(lg >= 0, lg if has_empty else lg - 1, 0)
        dipper_mass = torch.where(lg >= 0, theta[1:n_mass][col], 0.0)
        return pr._replace(grid=pr.grid._replace(masses=(theta[0], dipper_mass)))

    if cfg.drive_friction:
        v_s = cfg.friction_speed
        if v_s is None:
            v_s = min(cfg.friction_speeds,
                      key=lambda v: _friction_cost(problem, s0, v, with_load))  # fmt: skip
        problem = problem._replace(friction_speed=v_s)
    passes = max(2 if cfg.relative_noise else 1, cfg.friction_passes if cfg.drive_friction else 1)
    fitted_with = problem  # the problem (weights, |F̂_load|) the last fit solved
    for _ in range(passes):
        n_theta = _design(problem, s0).shape[-1]  # masses, then the friction columns
        fitted_with = problem
        axes = (0, 1) if cfg.identify_sheave else ()
        fit = _fit(problem, s0, axes, cfg, reach)
        loose = tuple(a for k, a in enumerate(axes) if not float(fit.errors[n_theta + k]) < limit)
        if loose:  # hold the loose coordinates at the believed values, refit the rest
            axes = tuple(a for a in axes if a not in loose)
            fit = _fit(problem, s0, axes, cfg, reach)
        if cfg.relative_noise:  # σ ∝ |F|: weight by the fitted (not the noisy) force
            fitted = (_design(problem, fit.sheave) @ fit.theta).view(-1, 2) / problem.weights
            sigma = fitted.abs().clamp(min=0.1 * scale)
            problem = problem._replace(weights=1.0 / sigma)
        if cfg.drive_friction:  # the load part's regressor: |F̂_load| of this pass
            problem = with_load(problem, fit.theta, fit.sheave)
    friction, friction_force = None, torch.zeros_like(forces)
    if cfg.drive_friction:  # the last fit's friction, with the |F̂_load| that fit used
        columns = _friction_forces(fitted_with, fit.sheave)
        assert columns is not None
        friction_force = columns @ fit.theta[n_mass:n_theta]
        friction = _friction_estimate(fit.theta[n_mass:n_theta], fit.errors[n_mass:n_theta],
                                      fitted_with.friction_speed)  # fmt: skip
    problem = fitted_with
    raw = fit.residual.view(-1, 2) / problem.weights
    rms = raw.square().mean(0).sqrt()
    relative = float(fit.residual.norm() / _target(problem).norm())

    problems: list[str] = []
    est: list[ParameterEstimate] = []

    def add(name: str, value: float, err: float, scale: float, enough: bool, why: str) -> None:
        ok = enough and math.isfinite(err) and err < scale
        if enough and not ok:
            why = f"standard error {err:.3g} above the limit {scale:.4g}"
        if not ok:
            problems.append(f"{name} not identified: {why}")
        est.append(ParameterEstimate(name, value if ok else float(getattr(believed, name)),
                                     float(getattr(believed, name)), err, ok))  # fmt: skip

    theta, se = fit.theta, fit.errors
    mass_limit = cfg.max_relative_error
    add("handle_mass", float(theta[0]), float(se[0]), mass_limit * abs(float(theta[0])), True, "")
    m0 = float(theta[1]) if has_empty else float("nan")
    add("dipper_mass", m0, float(se[1]) if has_empty else math.inf, mass_limit * abs(m0),
        n_empty >= cfg.min_empty_samples,
        f"{n_empty} empty-dipper samples (before the dipper enters the pile), fewer than "
        f"{cfg.min_empty_samples}")  # fmt: skip
    for axis, name in enumerate(("sheave_x", "sheave_y")):
        err = float(se[n_theta + axes.index(axis)]) if axis in axes else math.inf
        why = ("sheave search switched off" if not cfg.identify_sheave else
               "its standard error in the 2-D search was above the limit; held at the believed "
               "value (the out-of-pile motion does not separate it from the masses)")  # fmt: skip
        add(name, fit.sheave[axis], err, limit, axis in axes, why)
    if fit.condition > cfg.max_condition:
        problems.append(
            f"ill-conditioned: condition number {fit.condition:.3g} above "
            f"{cfg.max_condition:g} (too little variety of motion out of the pile)"
        )
    empty_m0 = theta[1] if has_empty else torch.tensor(believed.dipper_mass, dtype=q.dtype)
    loaded = theta[n_mass - k_seg : n_mass] - empty_m0
    inconsistent: list[str] = []
    if k_seg:
        mean, mean_se = loaded.mean(), se[n_mass - k_seg : n_mass].square().sum().sqrt() / k_seg
        if float(mean + 3.0 * mean_se) < 0:
            inconsistent.append(f"the loaded segments' mean loaded mass is negative "
                                f"({float(mean):.0f} ± {float(mean_se):.0f} kg)")  # fmt: skip
    box = cfg.sheave_search * reach
    for axis, name in enumerate(("sheave_x", "sheave_y")):
        shift = fit.sheave[axis] - float(getattr(believed, name))
        if axis in axes and abs(shift) > box:
            inconsistent.append(f"{name} moved {shift:+.2f} m, outside the searched "
                                f"±{box:.2f} m")  # fmt: skip
    if inconsistent:
        # the rigid body does not explain the out-of-pile forces (drive friction or sensor
        # lag, docs/model.md "Identifiability of the rigid body"): nothing of the fit is trusted
        problems.append(
            "physically inconsistent: " + "; ".join(inconsistent) + ": the rigid-body model "
            "does not explain the out-of-pile motor forces (drive friction or sensor lag?), so "
            "the believed shovel is kept"
        )
        est = [p._replace(value=p.believed, identified=False) for p in est]
    changes: dict[str, Any] = {p.name: p.value for p in est if p.identified}
    base = _base(q, qd, qdd, label, forces - friction_force, problem.weights, fit.sheave, g,
                 theta, has_empty, L_b, L_d)  # fmt: skip
    return IdentificationResult(
        shovel=replace(believed, **changes),
        believed=believed,
        parameters=tuple(est),
        loaded_masses=loaded.detach(),
        base=base,
        residual_rms=(float(rms[0]), float(rms[1])),
        relative_residual=relative,
        condition_number=fit.condition,
        empty_samples=n_empty,
        loaded_samples=n_loaded,
        well_posed=not problems,
        problems=tuple(problems),
        friction=friction,
    )


def _friction_cost(p: _Problem, sheave: tuple[float, float], speed: float,
                   with_load: Callable[[_Problem, Tensor, tuple[float, float]], _Problem]
                   ) -> float:  # fmt: skip
    """‖W r‖² of the friction fit at ``sheave`` with v_s = ``speed`` (the RMS weights of ``p``)
    after two passes of the load part's fixed point (``with_load``): what picks v_s."""
    p = p._replace(friction_speed=speed)
    for _ in range(2):
        p = with_load(p, _solve(p, sheave)[0], sheave)
    return float(_solve(p, sheave)[1].square().sum())


def _friction_estimate(values: Tensor, errors: Tensor, speed: float) -> FrictionEstimate:
    """:class:`FrictionEstimate` from the friction part of θ, [F_c,h, F_c,c, b_h, b_c(, μ_h,
    μ_c)], and its standard errors (μ = 0, error ∞, when the fit had no μ columns)."""
    v = [float(x) for x in values]
    e = [float(x) for x in errors]
    if len(v) == 4:
        v, e = [*v, 0.0, 0.0], [*e, math.inf, math.inf]
    return FrictionEstimate(
        coulomb=(v[0], v[1]), load=(v[4], v[5]), viscous=(v[2], v[3]),
        standard_errors=((e[0], e[1]), (e[4], e[5]), (e[2], e[3])), smoothing_speed=speed,
    )  # fmt: skip


def _base(q: Tensor, qd: Tensor, qdd: Tensor, label: Tensor, forces: Tensor, weights: Tensor,
          sheave: tuple[float, float], g: float, theta: Tensor, has_empty: bool, L_b: float,
          L_d: float) -> BaseParameters | None:  # fmt: skip
    """π₁, π₂, π₃ of the empty-dipper samples at the identified sheave (no lengths used)."""
    empty = label == 0
    if int(empty.sum()) < 6 or not has_empty:
        return None
    sel = label[label >= 0] == 0
    sub = _Problem(q[empty], forces[sel], base_regressors(q[empty], qd[empty], qdd[empty], g),
                   weights[sel])  # fmt: skip
    a, b = _design(sub, sheave), _target(sub)
    pi = torch.linalg.lstsq(a, b.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    res = b - a @ pi
    norms = a.norm(dim=0).clamp(min=1e-300)
    sv = torch.linalg.svdvals(a / norms)
    cov = float(res.square().sum()) / max(1, a.shape[0] - 3) * torch.linalg.pinv(a.T @ a)
    se = cov.diagonal().clamp(min=0).sqrt()
    m_b, m_0 = float(theta[0]), float(theta[1])
    return BaseParameters(
        values=(float(pi[0]), float(pi[1]), float(pi[2])),
        standard_errors=(float(se[0]), float(se[1]), float(se[2])),
        condition_number=float(sv[0] / sv[-1]),
        pi3_from_lengths=(m_b * L_b * L_b + m_0 * L_d * L_d) / 3.0,
    )
