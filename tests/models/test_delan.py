"""The generic feed-forward DeLaN: exact Jacobians, Lagrangian structure, and a fit."""

from __future__ import annotations

import pytest
import torch

from hpinn.models import DeLaN, DeLaNConfig, euler_lagrange
from hpinn.models._nets import JacobianMLP
from hpinn.physics import dynamics
from hpinn.physics.config import ShovelConfig

F64 = torch.float64


def _delan(n: int = 3, seed: int = 0, activation: str = "softplus") -> DeLaN:
    torch.manual_seed(seed)
    return DeLaN(
        DeLaNConfig(n_dof=n, hidden=32, activation=activation),  # type: ignore[arg-type]
        q_mean=torch.linspace(0.1, 0.5, n),
        q_scale=torch.linspace(0.5, 2.0, n),
        mass_scale=torch.linspace(1.0, 10.0, n),
        potential_scale=5.0,
    ).double()


def _states(n: int, batch: int = 5, seed: int = 1) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(batch, n, generator=g, dtype=F64) for _ in range(3))


@pytest.mark.parametrize("activation", ["softplus", "tanh"])
def test_jacobian_mlp_matches_autograd(activation: str) -> None:
    torch.manual_seed(0)
    net = JacobianMLP(5, 16, 3, 4, (1, 3), activation).double()  # type: ignore[arg-type]
    x = torch.randn(7, 5, dtype=F64)
    value, jac = net(x)
    full = torch.autograd.functional.jacobian(lambda z: net(z).value.sum(0), x)  # (4, 7, 5)
    expected = full.permute(1, 0, 2)[..., [1, 3]]
    torch.testing.assert_close(value, net(x).value)
    torch.testing.assert_close(jac, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("activation", ["softplus", "tanh"])
def test_mass_and_potential_derivatives_match_autograd(activation: str) -> None:
    model = _delan(activation=activation)
    q, _, _ = _states(3)
    _, dH, _, dV = model.mass_and_potential(q)
    jac_h = torch.autograd.functional.jacobian(lambda x: model.mass_and_potential(x)[0].sum(0), q)
    jac_v = torch.autograd.functional.jacobian(lambda x: model.mass_and_potential(x)[2].sum(0), q)
    torch.testing.assert_close(dH, jac_h.permute(2, 0, 1, 3), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(dV, jac_v, rtol=1e-10, atol=1e-12)


def test_mass_matrix_is_symmetric_positive_definite() -> None:
    model = _delan(n=4)
    q = 10.0 * torch.randn(200, 4, dtype=F64)  # far outside the normalised range too
    with torch.no_grad():
        H = model.mass_and_potential(q)[0]
    torch.testing.assert_close(H, H.transpose(-1, -2), rtol=0, atol=0)
    assert bool((torch.linalg.eigvalsh(H) > 0).all())


def test_skew_symmetry_of_coriolis() -> None:
    """q̇ᵀ(Ḣ − 2C)q̇ = 0 with c = C q̇: the Coriolis force does no net work."""
    model = _delan()
    q, qd, qdd = _states(3)
    with torch.no_grad():
        H, dH, V, dV = model.mass_and_potential(q)
        terms = euler_lagrange(H, dH, V, dV, qd, qdd)
    h_dot = torch.einsum("...ijk,...k->...ij", dH, qd)
    lhs = torch.einsum("...i,...ij,...j->...", qd, h_dot, qd) - 2.0 * (qd * terms.c).sum(-1)
    assert float(lhs.abs().max()) < 1e-10 * float(terms.c.abs().max() * qd.abs().max())
    # and c is not trivially zero
    assert float(terms.c.abs().max()) > 1e-3


def test_forward_dynamics_inverts_inverse_dynamics() -> None:
    model = _delan()
    q, qd, qdd = _states(3)
    tau = model.inverse_dynamics(q, qd, qdd).tau
    torch.testing.assert_close(model.forward_dynamics(q, qd, tau), qdd, rtol=1e-9, atol=1e-10)


def test_power_equals_energy_rate_along_a_trajectory() -> None:
    """d(T + V)/dt = q̇·τ (conservative, configuration-only H): checked by a central difference."""
    model = _delan(n=2)
    t = torch.linspace(0.0, 1.0, 2001, dtype=F64)
    q = torch.stack([0.3 + 0.5 * torch.sin(2 * t), 1.0 + t**2], -1)
    qd = torch.stack([torch.cos(2 * t), 2 * t], -1)
    qdd = torch.stack([-2 * torch.sin(2 * t), 2 * torch.ones_like(t)], -1)
    out = model.inverse_dynamics(q, qd, qdd)
    energy = out.T + out.V
    dt = float(t[1] - t[0])
    rate = (energy[2:] - energy[:-2]) / (2 * dt)
    torch.testing.assert_close(rate, out.dEdt[1:-1], rtol=1e-5, atol=1e-6)


def test_config_round_trip_and_errors() -> None:
    cfg = DeLaNConfig(n_dof=3, hidden=8)
    assert DeLaNConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="hiden"):
        DeLaNConfig.from_dict({"hiden": 8})
    with pytest.raises(ValueError, match="n_dof"):
        DeLaNConfig(n_dof=0)


def test_fits_the_shovel_rigid_body(wk55: ShovelConfig) -> None:
    """A DeLaN trained on τ of the constant-load shovel learns its dynamics."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(3)
    n = 256
    lb = wk55.handle_length
    q = torch.stack(
        [
            0.2 + 0.6 * torch.rand(n, generator=g, dtype=F64),
            (0.6 + 0.3 * torch.rand(n, generator=g, dtype=F64)) * lb,
        ],
        -1,
    )
    qd = 0.3 * torch.randn(n, 2, generator=g, dtype=F64)
    qdd = 0.3 * torch.randn(n, 2, generator=g, dtype=F64)
    masses = dynamics.ShovelMasses.from_config(wk55, loaded_mass=40_000.0)
    tau = dynamics.inverse_dynamics(q, qd, qdd, masses)
    m_diag = dynamics.mass_matrix(
        q[:, 1], masses.handle_mass, lb, masses.dipper_mass, wk55.dipper_length
    )
    model = DeLaN(
        DeLaNConfig(n_dof=2, hidden=32),
        q_mean=q.mean(0),
        q_scale=q.std(0),
        mass_scale=m_diag.diagonal(dim1=-2, dim2=-1).mean(0),
        potential_scale=float(tau[:, 0].abs().mean()),
    ).double()
    scale = tau.std(0)

    def loss() -> torch.Tensor:
        return ((model.inverse_dynamics(q, qd, qdd).tau - tau) / scale).square().mean()

    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    initial = float(loss().detach())
    for _ in range(200):
        opt.zero_grad()
        value = loss()
        value.backward()
        opt.step()
    final = float(loss().detach())
    assert final < 0.05 * initial, (initial, final)
    assert final < 0.02
