"""Extended DeLaN (paper §3.1): a history-dependent mass matrix and potential from an LSTM.

The paper replaces DeLaN's feed-forward networks by an LSTM over x = [ψ, r, ψ̇, ṙ, ψ̈, r̈, d],
because the loaded material makes the mass, inertia and centroid of the dipper depend on the
digging history. To keep the partial derivatives ∂H/∂q and ∂V/∂q of Eq. 8 exact, the history and
the current configuration enter separately:

    h_{t−1} = LSTM(x̃₀ … x̃_{t−1})          (zeros at t = 0: nothing dug yet)
    L_t, Ṽ_t = head(q̃_t, d̃_t, h_{t−1})    (feed-forward, exact Jacobian w.r.t. q̃_t)

so ∂/∂q is the derivative w.r.t. the current configuration at a fixed history, and the total
time derivative Ḣ comes from the H time series by the central-difference differentiator
(erratum 6). Lagrange then gives the growing-load generalized force of conventions §2,

    Q_dyn = d/dt(H q̇) − ∂T/∂q + ∂V/∂q = H q̈ + Ḣ q̇ − ½ [q̇ᵀ ∂H/∂q_k q̇]_k + ∂V/∂q.

Three structures (``structure``), from the most to the least physics:

* ``"rigid-load"`` (default): the load is material inside the dipper, so the dynamic part is
  the rigid body of conventions §2 with m_d = m_0 + m̂_t, and the network learns only the loaded mass
  from the history, m̂_t = γ V_cap · softplus(z(h_{t−1})) ≥ 0 (independent of the current q, so
  ∂H/∂q and ∂V/∂q are the rigid ones, exactly). Then H = M(q; m_0 + m̂_t), V = V(q; m_0 + m̂_t)
  and Q_dyn = inverse_dynamics(q, q̇, q̈; m_0 + m̂_t, ṁ_t) of :mod:`hpinn.physics.dynamics`,
  with ṁ_t the central difference of the m̂_t series (erratum 6). Why the default: with a free
  history-dependent V, ∂V/∂q at each step is an arbitrary vector, so the dynamic part can absorb
  the component of the force balance along F_n's direction and F_n is not identifiable
  (measured: hoist/crowd R² > 0.99 but F_n R² < 0 on simulated WK-55 data); constraining the
  load's share to a mass makes the force balance determine F_n.
* ``"rigid+delan"``: the learned terms add to the rigid-body terms of the *empty* shovel,
  H = M_rigid(q; m_0) + S L Lᵀ S, V = V_rigid(q; m_0) + P · Ṽ, S = diag(√mass_scale), P the
  generalized-force scale of ψ; loaded mass reported as H_rr − (m_b + m_0) (M_rr = m_b + m_d).
* ``"delan"``: no prior, H = S L Lᵀ S, V = P·Ṽ (the paper's extended DeLaN as described);
  loaded mass reported as H_rr − (m_b + m_0).
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from hpinn.models._features import masked_time_derivative
from hpinn.models._lagrangian import LagrangianTerms, euler_lagrange
from hpinn.models._nets import (
    Activation,
    JacobianMLP,
    lower_triangular,
    lstm_outputs,
    sequential_numpy,
    softplus_numpy,
)
from hpinn.physics import dynamics
from hpinn.physics._tensor import numpy_path
from hpinn.physics.config import ShovelConfig

__all__ = ["DynamicsStructure", "ExtendedDeLaN", "ExtendedDeLaNOutput", "history_euler_lagrange"]

DynamicsStructure = Literal["rigid-load", "rigid+delan", "delan"]
STRUCTURES: tuple[str, ...] = ("rigid-load", "rigid+delan", "delan")


def history_euler_lagrange(
    H: Tensor,
    dH_dq: Tensor,
    V: Tensor,
    dV_dq: Tensor,
    qd: Tensor,
    qdd: Tensor,
    dt: Tensor,
    mask: Tensor,
) -> LagrangianTerms:
    """Eq. 8 for a history-dependent H: Ḣ from the time series (erratum 6).

    τ = H q̈ + Ḣ q̇ − ½ [q̇ᵀ ∂H/∂q_k q̇]_k + ∂V/∂q = d/dt(H q̇) − ∂T/∂q + ∂V/∂q, with Ḣ the
    masked central difference of the ``(B, T, n, n)`` series H and ∂H/∂q, ∂V/∂q the partial
    derivatives at a fixed history. For the rigid shovel with a growing load (H = M(r, m_t(t)))
    this is the growing-load inverse dynamics of conventions §2 up to the differentiator's O(Δt²).

    Args:
        H: ``(B, T, n, n)``; dH_dq: ``(B, T, n, n, n)``; V: ``(B, T)``; dV_dq: ``(B, T, n)``.
        qd, qdd: ``(B, T, n)``; dt: ``(B,)`` (s); mask: ``(B, T)`` real samples.
    """
    H_dot = masked_time_derivative(H, dt, mask)
    return euler_lagrange(H, dH_dq, V, dV_dq, qd, qdd, H_dot=H_dot)


class ExtendedDeLaNOutput(NamedTuple):
    """Per-step outputs of the extended DeLaN (SI units).

    Attributes:
        generalized_force: ``(B, T, 2)`` Q_dyn, the inverse dynamics f⁻¹ [N·m, N].
        mass_matrix: ``(B, T, 2, 2)`` H.
        kinetic_energy: ``(B, T)`` T = ½ q̇ᵀ H q̇ (J).
        potential_energy: ``(B, T)`` V (J), relative to the height of O (with a rigid prior)
            or to the network's own reference (``"delan"``).
        loaded_mass: ``(B, T)`` m̂_t (``"rigid-load"``) or H_rr − (m_b + m_0) (kg).
    """

    generalized_force: Tensor
    mass_matrix: Tensor
    kinetic_energy: Tensor
    potential_energy: Tensor
    loaded_mass: Tensor


class ExtendedDeLaN(nn.Module):
    """LSTM-based DeLaN for the 2-DOF shovel (see the module docstring).

    Args:
        in_features: size of the normalised input x̃ (7).
        hidden: LSTM and head width.
        lstm_layers: stacked LSTM layers of the history encoder.
        head_layers: hidden layers of the (shared) L and V head.
        activation: heads' non-linearity.
        diagonal_shift: ε added to the softplus diagonal of L.
        structure: ``"rigid-load"``, ``"rigid+delan"`` or ``"delan"`` (module docstring).
    """

    def __init__(
        self,
        in_features: int,
        hidden: int,
        lstm_layers: int,
        head_layers: int,
        activation: Activation,
        diagonal_shift: float,
        structure: DynamicsStructure,
    ) -> None:
        super().__init__()
        if structure not in STRUCTURES:
            raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
        self.hidden = hidden
        self.diagonal_shift = diagonal_shift
        self.structure: DynamicsStructure = structure
        self.lstm = nn.LSTM(in_features, hidden, num_layers=lstm_layers, batch_first=True)
        if structure == "rigid-load":
            # m̂_t from the history only: an MLP of h_{t−1}; starts near an empty dipper.
            layers: list[nn.Module] = []
            for _ in range(head_layers):
                layers += [nn.Linear(hidden, hidden), nn.Tanh()]
            final = nn.Linear(hidden, 1)
            nn.init.constant_(final.bias, -3.0)  # softplus(−3) ≈ 5 % of a full dipper
            self.mass_head = nn.Sequential(*layers, final)
        else:
            head_in = 3 + hidden  # [q̃ (2), d̃ (1), h_{t−1}]
            # One head for both (3 entries of L, then Ṽ): half the cost of two heads.
            self.head = JacobianMLP(head_in, hidden, head_layers, 4, (0, 1), activation)

    def forward(
        self,
        x: Tensor,
        q: Tensor,
        qd: Tensor,
        qdd: Tensor,
        dt: Tensor,
        mask: Tensor,
        shovel: ShovelConfig,
        q_scale: Tensor,
        mass_scale: Tensor,
        potential_scale: Tensor,
        full_load: float,
        terms: dynamics.MotionTerms | None = None,
    ) -> ExtendedDeLaNOutput:
        """Evaluate Q_dyn and the energies of padded-and-held sequences.

        Args:
            x: ``(B, T, 7)`` normalised inputs x̃ (columns 0–1: q̃, column 6: d̃).
            q, qd, qdd: ``(B, T, 2)`` joint positions, velocities, accelerations (SI).
            dt: ``(B,)`` sampling intervals (s).
            mask: ``(B, T)`` real samples.
            shovel: rigid-body parameters for the prior and the loaded-mass estimate.
            q_scale: ``(2,)`` scales of q̃ (rad, m): ∂/∂q = ∂/∂q̃ / q_scale.
            mass_scale: ``(2,)`` [kg·m², kg] scales of H.
            potential_scale: scalar J scale of V.
            full_load: γ V_cap (kg), the scale of m̂_t (``"rigid-load"``).
            terms: the motion's :func:`hpinn.physics.dynamics.motion_terms` (empty dipper),
                when already computed (``"rigid-load"``; computed here otherwise).
        """
        b = x.shape[0]
        h = lstm_outputs(self.lstm, x)  # (B, T, hidden)
        if self.structure == "rigid-load":
            return self._rigid_load(h, q, qd, qdd, dt, mask, shovel, full_load, terms)
        h_prev = torch.cat([h.new_zeros(b, 1, self.hidden), h[:, :-1]], dim=1)  # history < t
        head_in = torch.cat([x[..., 0:2], x[..., 6:7], h_prev], dim=-1)  # (B, T, 3 + hidden)
        out, out_jac = self.head(head_in)  # (B, T, 4), (B, T, 4, 2)
        L, dL = lower_triangular(out[..., :3], out_jac[..., :3, :], 2, self.diagonal_shift)
        s = mass_scale.sqrt()
        outer = s.unsqueeze(-1) * s.unsqueeze(-2)  # (2, 2)
        H_net = (L @ L.transpose(-1, -2)) * outer  # (B, T, 2, 2)
        dLLt = torch.einsum("...iak,...ja->...ijk", dL, L)
        dH_net = (dLLt + dLLt.transpose(-2, -3)) * outer.unsqueeze(-1) / q_scale  # (B,T,2,2,2)
        V_net = potential_scale * out[..., 3]  # (B, T)
        dV_net = potential_scale * out_jac[..., 3, :] / q_scale  # (B, T, 2)
        learned = history_euler_lagrange(H_net, dH_net, V_net, dV_net, qd, qdd, dt, mask)
        empty_front_end = shovel.handle_mass + shovel.dipper_mass
        if self.structure == "delan":
            return ExtendedDeLaNOutput(
                generalized_force=learned.tau,
                mass_matrix=H_net,
                kinetic_energy=learned.T,
                potential_energy=learned.V,
                loaded_mass=H_net[..., 1, 1] - empty_front_end,
            )
        masses = dynamics.ShovelMasses.from_config(shovel)  # empty dipper: m_d = m_0
        rigid_q = dynamics.inverse_dynamics(q, qd, qdd, masses)
        rigid_h = dynamics.mass_matrix(
            q[..., 1], masses.handle_mass, masses.handle_length, masses.dipper_mass,
            masses.dipper_length,
        )  # fmt: skip
        return ExtendedDeLaNOutput(
            generalized_force=rigid_q + learned.tau,
            mass_matrix=rigid_h + H_net,
            kinetic_energy=dynamics.kinetic_energy(q, qd, masses) + learned.T,
            potential_energy=dynamics.potential_energy(q, masses) + learned.V,
            loaded_mass=H_net[..., 1, 1],
        )

    def _rigid_load(
        self,
        h: Tensor,
        q: Tensor,
        qd: Tensor,
        qdd: Tensor,
        dt: Tensor,
        mask: Tensor,
        shovel: ShovelConfig,
        full_load: float,
        terms: dynamics.MotionTerms | None,
    ) -> ExtendedDeLaNOutput:
        """The ``"rigid-load"`` structure: rigid body with the learned loaded mass m̂_t.

        The rigid body is affine in m̂_t and ṁ_t (:func:`hpinn.physics.dynamics.motion_terms`),
        so its motion-only coefficients are computed once (or given) and the terms that carry
        the network's gradient are a few products: Q = Q₀ + m̂_t ∂Q/∂m_t + ṁ_t ∂Q/∂ṁ_t.
        """
        # m̂_t of the history h_{t−1} (h_{−1} = 0)
        graph = torch.is_grad_enabled() and h.requires_grad
        if graph:
            # training: the head of each h_t is the next step's m̂, so it runs on h itself and
            # its (B, T, 1) output is shifted, not the (B, T, hidden) input (nor its gradient)
            first = self.mass_head(h.new_zeros(1, 1, self.hidden)).expand(h.shape[0], 1, 1)
            z = torch.cat([first, self.mass_head(h)[:, :-1]], dim=1)
            loaded = full_load * torch.nn.functional.softplus(z.squeeze(-1))
        elif numpy_path(dt, h, elements=h.shape[0] * h.shape[1]):  # a short window: NumPy
            return self._rigid_load_numpy(h, q, qd, qdd, dt, mask, shovel, full_load, terms)
        else:
            start = h.new_zeros(h.shape[0], 1, self.hidden)
            z = self.mass_head(torch.cat([start, h[:, :-1]], dim=1))
            loaded = full_load * torch.nn.functional.softplus(z.squeeze(-1))
        rate = masked_time_derivative(loaded, dt, mask)  # ṁ_t from the series (erratum 6)
        if terms is None:
            terms = dynamics.motion_terms(
                q, qd, qdd, dynamics.ShovelMasses.from_config(shovel),
                (shovel.sheave_x, shovel.sheave_y),
            )  # fmt: skip
        i_o = terms.inertia + loaded * terms.load_share
        zero = torch.zeros_like(i_o)
        mass = torch.stack([i_o, zero, zero, loaded + terms.total_mass], dim=-1)
        return ExtendedDeLaNOutput(
            generalized_force=terms.generalized_force(loaded, rate),
            mass_matrix=mass.view(*i_o.shape, 2, 2),
            kinetic_energy=terms.kinetic_energy + loaded * terms.kinetic_per_mass,
            potential_energy=terms.potential_energy + loaded * terms.potential_per_mass,
            loaded_mass=loaded,
        )

    def _rigid_load_numpy(
        self,
        h: Tensor,
        q: Tensor,
        qd: Tensor,
        qdd: Tensor,
        dt: Tensor,
        mask: Tensor,
        shovel: ShovelConfig,
        full_load: float,
        terms: dynamics.MotionTerms | None,
    ) -> ExtendedDeLaNOutput:
        """:meth:`_rigid_load` without a graph on a short window, in NumPy: the same mass head,
        softplus and affine terms (``MotionTerms`` methods on array views), to float rounding
        (``tests/models/test_hpinn.py`` compares the two paths)."""
        if terms is None:
            terms = dynamics.motion_terms(
                q, qd, qdd, dynamics.ShovelMasses.from_config(shovel),
                (shovel.sheave_x, shovel.sheave_y),
            )  # fmt: skip
        past = np.concatenate([np.zeros_like(h.numpy()[:, :1]), h.numpy()[:, :-1]], axis=1)
        z = sequential_numpy(self.mass_head, past)[..., 0]  # m̂_t of h_{t−1} (h_{−1} = 0)
        loaded = z.dtype.type(full_load) * softplus_numpy(z)
        rate = masked_time_derivative(torch.from_numpy(loaded), dt, mask).numpy()
        arrays = terms.arrays(("force", "force_per_mass", "force_per_rate", "inertia",
                               "load_share", "kinetic_energy", "kinetic_per_mass",
                               "potential_energy", "potential_per_mass"))  # fmt: skip
        mass = np.zeros((*loaded.shape, 2, 2), dtype=loaded.dtype)
        mass[..., 0, 0] = arrays.inertia + loaded * arrays.load_share
        mass[..., 1, 1] = loaded + arrays.total_mass
        return ExtendedDeLaNOutput(
            generalized_force=torch.from_numpy(arrays.generalized_force(loaded, rate)),
            mass_matrix=torch.from_numpy(mass),
            kinetic_energy=torch.from_numpy(
                arrays.kinetic_energy + loaded * arrays.kinetic_per_mass
            ),
            potential_energy=torch.from_numpy(
                arrays.potential_energy + loaded * arrays.potential_per_mass
            ),
            loaded_mass=torch.from_numpy(loaded),
        )
