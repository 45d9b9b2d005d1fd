"""Rigid-body dynamics against Pinocchio (RNEA/CRBA) and against Lagrange by autograd."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import torch

from hpinn.physics.config import ShovelConfig, load_shovel
from hpinn.physics.dynamics import (
    ShovelMasses,
    coriolis,
    gravity_torque,
    inertia_about_o,
    inertia_derivative,
    inverse_dynamics,
    kinetic_energy,
    load_gain_force,
    mass_matrix,
    motor_forces_from_generalized,
    motor_forces_from_motion,
    motor_generalized_force,
    potential_energy,
    resistance_generalized_force,
    rigid_body_terms,
)

F64 = torch.float64


def _rod(mass: float, length: float, com_along_handle: float) -> pin.Inertia:
    """Uniform thin rod along the joint frame's −y axis (the handle axis u at ψ = 0)."""
    inertia = np.diag([mass * length**2 / 12.0, 0.0, mass * length**2 / 12.0])
    return pin.Inertia(mass, np.array([0.0, -com_along_handle, 0.0]), inertia)


def _pinocchio_model(masses: ShovelMasses) -> tuple[pin.Model, pin.Data]:
    """Revolute joint about z at O, then a prismatic joint along the handle carrying both rods.

    At ψ = 0 the handle hangs along −y; rotating by ψ about z gives u = (sin ψ, −cos ψ). The
    handle spans [r − L_b, r] (centre at r − L_b/2) and the dipper [r, r + L_d] (centre at
    r + L_d/2) along the prismatic axis, both moving with r.
    """
    m_b, l_b = float(masses.handle_mass), float(masses.handle_length)
    m_d, l_d = float(masses.dipper_mass), float(masses.dipper_length)
    model = pin.Model()
    model.gravity = pin.Motion(np.array([0.0, -float(masses.gravity), 0.0]), np.zeros(3))
    j_psi = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "psi")
    j_r = model.addJoint(
        j_psi, pin.JointModelPrismaticUnaligned(np.array([0.0, -1.0, 0.0])), pin.SE3.Identity(), "r"
    )
    model.appendBodyToJoint(j_r, _rod(m_b, l_b, -l_b / 2.0), pin.SE3.Identity())
    model.appendBodyToJoint(j_r, _rod(m_d, l_d, l_d / 2.0), pin.SE3.Identity())
    return model, model.createData()


def _masses(shovel: ShovelConfig, fill: float) -> ShovelMasses:
    payload = fill * 1800.0 * shovel.dipper_capacity
    return ShovelMasses.from_config(shovel, payload)


@pytest.mark.parametrize(
    ("shovel_name", "fill"), [("prototype", 0.0), ("prototype", 0.7), ("wk55", 1.0)]
)
def test_inverse_dynamics_matches_pinocchio_rnea(shovel_name: str, fill: float) -> None:
    shovel = load_shovel(shovel_name)
    masses = _masses(shovel, fill)
    model, data = _pinocchio_model(masses)
    scale = shovel.handle_length
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(40):
        q = np.array([rng.uniform(-1.0, 2.2), rng.uniform(0.3, 1.2) * scale])
        v = np.array([rng.normal(0.0, 0.3), rng.normal(0.0, 0.1 * scale)])
        a = np.array([rng.normal(0.0, 0.3), rng.normal(0.0, 0.1 * scale)])
        tau = pin.rnea(model, data, q, v, a)
        ours = inverse_dynamics(
            torch.tensor(q, dtype=F64),
            torch.tensor(v, dtype=F64),
            torch.tensor(a, dtype=F64),
            masses,
        ).numpy()
        worst = max(worst, float(np.max(np.abs(ours - tau) / np.maximum(np.abs(tau), 1e-300))))
        crba = pin.crba(model, data, q)
        crba = np.triu(crba) + np.triu(crba, 1).T
        m = mass_matrix(
            torch.tensor(q[1], dtype=F64),
            masses.handle_mass,
            masses.handle_length,
            masses.dipper_mass,
            masses.dipper_length,
        ).numpy()
        np.testing.assert_allclose(m, crba, rtol=1e-12, atol=1e-9 * np.abs(crba).max())
    assert worst <= 1e-9


def test_batched_inverse_dynamics_equals_pinocchio_per_sample() -> None:
    shovel = load_shovel("wk55")
    masses = _masses(shovel, 0.4)
    model, data = _pinocchio_model(masses)
    g = torch.Generator().manual_seed(0)
    q = torch.stack(
        [
            torch.empty(3, 4, dtype=F64).uniform_(0, 1.5, generator=g),
            torch.empty(3, 4, dtype=F64).uniform_(8, 13, generator=g),
        ],
        -1,
    )
    qd = torch.randn(3, 4, 2, dtype=F64, generator=g)
    qdd = torch.randn(3, 4, 2, dtype=F64, generator=g)
    ours = inverse_dynamics(q, qd, qdd, masses)
    assert ours.shape == (3, 4, 2)
    for i in range(3):
        for j in range(4):
            tau = pin.rnea(model, data, q[i, j].numpy(), qd[i, j].numpy(), qdd[i, j].numpy())
            np.testing.assert_allclose(ours[i, j].numpy(), tau, rtol=1e-9)


def test_mass_matrix_is_diagonal_positive_definite_and_matches_kinetic_energy() -> None:
    shovel = load_shovel("prototype")
    masses = _masses(shovel, 0.5)
    r = torch.linspace(0.2, 2.5, 9, dtype=F64)
    m = mass_matrix(
        r, masses.handle_mass, masses.handle_length, masses.dipper_mass, masses.dipper_length
    )
    assert m.shape == (9, 2, 2)
    assert float(m[:, 0, 1].abs().max()) == 0.0 and float(m[:, 1, 0].abs().max()) == 0.0
    assert bool((torch.linalg.eigvalsh(m) > 0).all())
    q = torch.stack([torch.full_like(r, 0.4), r], -1)
    qd = torch.stack([torch.full_like(r, 0.3), torch.full_like(r, -0.2)], -1)
    t_quad = 0.5 * (qd.unsqueeze(-2) @ m @ qd.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    torch.testing.assert_close(kinetic_energy(q, qd, masses), t_quad)


def test_inertia_derivative_erratum_4() -> None:
    """I_O′ = 2(m_b + m_d) r − (m_b L_b − m_d L_d); the printed (m_b L_d − m_d L_d) fails."""
    r = torch.tensor([0.5, 1.3, 2.0], dtype=F64, requires_grad=True)
    m_b, l_b, m_d, l_d = 129.38, 1.98, 400.0, 0.46
    i_o = inertia_about_o(r, m_b, l_b, m_d, l_d)
    (auto,) = torch.autograd.grad(i_o.sum(), r)
    torch.testing.assert_close(inertia_derivative(r.detach(), m_b, l_b, m_d, l_d), auto)
    printed = 2 * (m_b + m_d) * r.detach() - (m_b * l_d - m_d * l_d)
    assert float((printed - auto).abs().min()) > 100.0


def test_coriolis_and_gravity_are_the_lagrangian_terms() -> None:
    """c = Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q and g = ∂V/∂q, by autograd of T and V."""
    masses = _masses(load_shovel("wk55"), 0.8)
    g = torch.Generator().manual_seed(4)
    for _ in range(5):
        q = torch.tensor([0.2, 9.0], dtype=F64) + torch.rand(
            2, dtype=F64, generator=g
        ) * torch.tensor([1.2, 4.0], dtype=F64)
        qd = torch.randn(2, dtype=F64, generator=g)
        qv = q.clone().requires_grad_(True)
        qdv = qd.clone().requires_grad_(True)
        t = kinetic_energy(qv, qdv, masses)
        (dt_dq,) = torch.autograd.grad(t, qv, create_graph=True)
        (p,) = torch.autograd.grad(kinetic_energy(qv, qdv, masses), qdv, create_graph=True)
        # Ṁ q̇ = (∂p/∂q) q̇ at constant q̇
        jac = torch.stack([torch.autograd.grad(p[k], qv, retain_graph=True)[0] for k in (0, 1)])
        expected_c = jac @ qd - dt_dq.detach()
        torch.testing.assert_close(coriolis(q, qd, masses), expected_c.detach())
        (dv_dq,) = torch.autograd.grad(potential_energy(qv, masses), qv)
        torch.testing.assert_close(gravity_torque(q, masses), dv_dq)


def test_growing_load_inverse_dynamics_is_lagrange_with_dmdt() -> None:
    """Q = d/dt(∂T/∂q̇) − ∂T/∂q + ∂V/∂q with m_d(t), differentiated in time by autograd."""
    shovel = load_shovel("wk55")
    payload = 1800.0 * shovel.dipper_capacity
    for t0 in (0.5, 3.0, 7.5):
        t = torch.tensor(t0, dtype=F64, requires_grad=True)
        psi = 0.3 + 0.1 * t + 0.05 * torch.sin(1.3 * t)
        r = 9.5 + 0.25 * t + 0.2 * torch.cos(0.7 * t)
        m_t = payload * (1 - torch.exp(-0.3 * t))
        q = torch.stack([psi, r])
        (psi_d,) = torch.autograd.grad(psi, t, create_graph=True)
        (r_d,) = torch.autograd.grad(r, t, create_graph=True)
        (psi_dd,) = torch.autograd.grad(psi_d, t, create_graph=True)
        (r_dd,) = torch.autograd.grad(r_d, t, create_graph=True)
        (m_dot,) = torch.autograd.grad(m_t, t, create_graph=True)
        qd = torch.stack([psi_d, r_d])
        masses = ShovelMasses.from_config(shovel, m_t)
        # ∂T/∂q̇ and ∂T/∂q, ∂V/∂q at the current state, as functions of t
        qv = q.detach().clone().requires_grad_(True)
        qdv = qd.detach().clone().requires_grad_(True)
        lagr_masses = ShovelMasses.from_config(shovel, m_t.detach())
        t_val = kinetic_energy(qv, qdv, lagr_masses)
        dt_dq, _ = torch.autograd.grad(t_val, (qv, qdv))
        (dv_dq,) = torch.autograd.grad(potential_energy(qv, lagr_masses), qv)
        momentum = torch.stack(
            [
                inertia_about_o(
                    r,
                    shovel.handle_mass,
                    shovel.handle_length,
                    masses.dipper_mass,
                    shovel.dipper_length,
                )
                * psi_d,
                (shovel.handle_mass + masses.dipper_mass) * r_d,
            ]
        )
        dp_dt = torch.stack(
            [torch.autograd.grad(momentum[k], t, retain_graph=True)[0] for k in (0, 1)]
        )
        expected = dp_dt - dt_dq + dv_dq
        qdd = torch.stack([psi_dd, r_dd]).detach()
        ours = inverse_dynamics(
            q.detach(),
            qd.detach(),
            qdd,
            ShovelMasses.from_config(shovel, m_t.detach()),
            m_dot.detach(),
        )
        torch.testing.assert_close(ours, expected.detach(), rtol=1e-12, atol=1e-6)
        # and the ṁ term matters: leaving it out is off by ṁ (∂M/∂m) q̇
        const = inverse_dynamics(
            q.detach(), qd.detach(), qdd, ShovelMasses.from_config(shovel, m_t.detach())
        )
        gain = load_gain_force(q.detach(), qd.detach(), lagr_masses, m_dot.detach())
        torch.testing.assert_close(ours - const, gain)
        assert float(gain.abs().max()) > 1e3


def test_motor_force_inversion_round_trip_and_singularity() -> None:
    shovel = load_shovel("wk55")
    sheave = (shovel.sheave_x, shovel.sheave_y)
    g = torch.Generator().manual_seed(5)
    q = torch.stack(
        [
            torch.empty(20, dtype=F64).uniform_(0.0, 1.6, generator=g),
            torch.empty(20, dtype=F64).uniform_(8.0, 13.0, generator=g),
        ],
        -1,
    )
    hoist = torch.empty(20, dtype=F64).uniform_(0.0, 2e6, generator=g)
    crowd = torch.empty(20, dtype=F64).uniform_(-1e6, 1e6, generator=g)
    q_m = motor_generalized_force(q, hoist, crowd, sheave)
    back = motor_forces_from_generalized(q, q_m, sheave)
    torch.testing.assert_close(back.hoist, hoist)
    torch.testing.assert_close(back.crowd, crowd)
    # bail point on the line O-S: the rope is parallel to the handle
    psi = torch.tensor([3 * np.pi / 4], dtype=F64)  # u = (sin, −cos) = (0.707, 0.707)
    q_bad = torch.stack([psi, torch.tensor([5.0], dtype=F64)], -1)
    with pytest.raises(ValueError, match="parallel to the handle"):
        motor_forces_from_generalized(q_bad, torch.ones(1, 2, dtype=F64), sheave)


def test_motor_forces_from_motion_balance_the_equations_of_motion() -> None:
    shovel = load_shovel("wk55")
    sheave = (shovel.sheave_x, shovel.sheave_y)
    masses = ShovelMasses.from_config(shovel, torch.tensor([1e4, 5e4, 9e4], dtype=F64))
    q = torch.tensor([[0.3, 9.6], [0.8, 10.5], [1.3, 11.8]], dtype=F64)
    qd = torch.tensor([[0.1, 0.3], [0.12, 0.2], [0.08, 0.1]], dtype=F64)
    qdd = torch.tensor([[0.02, 0.05], [0.0, -0.03], [-0.02, -0.05]], dtype=F64)
    f_t = torch.tensor([2e5, 4e5, 1e5], dtype=F64)
    f_n = torch.tensor([5e4, -8e4, 2e4], dtype=F64)
    m_dot = torch.tensor([8e3, 6e3, 1e3], dtype=F64)
    forces = motor_forces_from_motion(q, qd, qdd, masses, sheave, f_t, f_n, m_dot)
    total = motor_generalized_force(
        q, forces.hoist, forces.crowd, sheave
    ) + resistance_generalized_force(q, qd, f_t, f_n, shovel.dipper_length)
    torch.testing.assert_close(total, inverse_dynamics(q, qd, qdd, masses, m_dot))
    assert bool((forces.hoist > 0).all())  # the rope pulls


def test_float32_matches_float64() -> None:
    masses = _masses(load_shovel("wk55"), 0.5)
    q = torch.tensor([[0.5, 10.0]], dtype=F64)
    qd = torch.tensor([[0.1, 0.2]], dtype=F64)
    qdd = torch.tensor([[0.01, 0.1]], dtype=F64)
    q64 = inverse_dynamics(q, qd, qdd, masses)
    q32 = inverse_dynamics(q.float(), qd.float(), qdd.float(), masses)
    assert q32.dtype == torch.float32
    torch.testing.assert_close(q32.double(), q64, rtol=1e-5, atol=0)


@pytest.mark.parametrize("growing", [False, True])
def test_rigid_body_terms_equal_the_separate_functions(growing: bool) -> None:
    """One pass (shared intermediates) gives Q, M, T, V of the separate functions (float64)."""
    shovel = load_shovel("wk55")
    g = torch.Generator().manual_seed(3)
    q = torch.stack([torch.rand(4, 50, generator=g, dtype=F64) * 1.2,
                     8 + 4 * torch.rand(4, 50, generator=g, dtype=F64)], -1)  # fmt: skip
    qd, qdd = (torch.randn(4, 50, 2, generator=g, dtype=F64) for _ in range(2))
    loaded = 3e4 * torch.rand(4, 50, generator=g, dtype=F64)
    rate = 1e4 * torch.randn(4, 50, generator=g, dtype=F64) if growing else None
    masses = ShovelMasses.from_config(shovel, loaded_mass=loaded)
    out = rigid_body_terms(q, qd, qdd, masses, m_d_dot=rate)
    m = masses
    expected = (
        inverse_dynamics(q, qd, qdd, masses, m_d_dot=rate),
        mass_matrix(q[..., 1], m.handle_mass, m.handle_length, m.dipper_mass, m.dipper_length),
        kinetic_energy(q, qd, masses),
        potential_energy(q, masses),
    )
    for got, want in zip(out, expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("growing", [False, True])
@pytest.mark.parametrize("graph", [True, False])
def test_motion_terms_equal_the_direct_functions(growing: bool, graph: bool) -> None:
    """The affine form in m_t, ṁ_t, F_t, F_n (handle frame, one sin/cos) gives the rigid-body
    terms, the resistance's and the motors' generalized forces and the motor-force inversion
    of the direct functions at any load (float64); without a graph (``graph=False``) a window
    this small takes the NumPy twin of the same formulas."""
    from hpinn.physics.dynamics import motion_terms
    from hpinn.physics.kinematics import tip_velocity

    shovel = load_shovel("wk55")
    sheave = (shovel.sheave_x, shovel.sheave_y)
    g = torch.Generator().manual_seed(5)
    q = torch.stack([torch.rand(3, 40, generator=g, dtype=F64) * 1.2,
                     8 + 4 * torch.rand(3, 40, generator=g, dtype=F64)], -1)  # fmt: skip
    qd, qdd = (torch.randn(3, 40, 2, generator=g, dtype=F64) for _ in range(2))
    loaded = 3e4 * torch.rand(3, 40, generator=g, dtype=F64)
    rate = 1e4 * torch.randn(3, 40, generator=g, dtype=F64) if growing else torch.zeros_like(loaded)
    f_t, f_n = (1e5 * torch.rand(3, 40, generator=g, dtype=F64) for _ in range(2))
    with torch.set_grad_enabled(graph):
        terms = motion_terms(q, qd, qdd, ShovelMasses.from_config(shovel), sheave)
    masses = ShovelMasses.from_config(shovel, loaded_mass=loaded)
    direct = rigid_body_terms(q, qd, qdd, masses, m_d_dot=rate)

    def close(got: torch.Tensor, want: torch.Tensor) -> None:
        torch.testing.assert_close(got, want, rtol=1e-11, atol=1e-9 * float(want.abs().max()))

    close(terms.generalized_force(loaded, rate), direct.generalized_force)
    close(terms.kinetic_energy + loaded * terms.kinetic_per_mass, direct.kinetic_energy)
    close(terms.potential_energy + loaded * terms.potential_per_mass, direct.potential_energy)
    close(terms.inertia + loaded * terms.load_share, direct.mass_matrix[..., 0, 0])
    close(terms.total_mass + loaded, direct.mass_matrix[..., 1, 1])
    speed = tip_velocity(*q.unbind(-1), *qd.unbind(-1), shovel.dipper_length).norm(dim=-1)
    close(terms.speed, speed)
    close(terms.resistance_force(f_t, f_n),
          resistance_generalized_force(q, qd, f_t, f_n, shovel.dipper_length))  # fmt: skip
    hoist, crowd = f_t + 1e5, f_n - 5e4
    q_m = motor_generalized_force(q, hoist, crowd, sheave)
    close(terms.motor_generalized_force(hoist, crowd), q_m)
    back = terms.motor_forces(q_m)
    want = motor_forces_from_generalized(q, q_m, sheave)
    close(back.hoist, want.hoist)
    close(back.crowd, want.crowd)
    assert terms.select([2]).force.shape == (1, 40, 2)


@pytest.mark.parametrize("graph", [True, False])
def test_motion_terms_name_a_singular_configuration(graph: bool) -> None:
    """r = 0 has no hoist lever: the same error as the motor-force inversion, with the index
    (torch and NumPy paths)."""
    from hpinn.physics.dynamics import SingularConfigurationError, motion_terms

    shovel = load_shovel("wk55")
    q = torch.tensor([[[0.3, 9.0], [0.3, 0.0]]], dtype=F64)
    with (
        torch.set_grad_enabled(graph),
        pytest.raises(SingularConfigurationError, match=r"index \(0, 1\)"),
    ):
        motion_terms(q, torch.zeros_like(q), torch.zeros_like(q), ShovelMasses.from_config(shovel),
                     (shovel.sheave_x, shovel.sheave_y))  # fmt: skip


@pytest.mark.parametrize(("dtype", "rtol"), [(F64, 1e-13), (torch.float32, 1e-6)])
def test_motion_terms_numpy_twin_gives_the_torch_values(
    dtype: torch.dtype, rtol: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A small no-gradient CPU input runs motion_terms in NumPy (hpinn.physics._tensor.
    numpy_path): every term, dtype and shape as the torch path's, to float rounding."""
    from hpinn.physics import _tensor
    from hpinn.physics.dynamics import motion_terms

    shovel = load_shovel("wk55")
    sheave, masses = (shovel.sheave_x, shovel.sheave_y), ShovelMasses.from_config(shovel)
    g = torch.Generator().manual_seed(6)
    q = torch.stack([torch.rand(2, 60, generator=g, dtype=F64) * 1.2,
                     8 + 4 * torch.rand(2, 60, generator=g, dtype=F64)], -1).to(dtype)  # fmt: skip
    qd, qdd = (torch.randn(2, 60, 2, generator=g, dtype=F64).to(dtype) for _ in range(2))
    with torch.inference_mode():
        twin = motion_terms(q, qd, qdd, masses, sheave)
        monkeypatch.setattr(_tensor, "NUMPY_MAX_ELEMENTS", 0)
        reference = motion_terms(q, qd, qdd, masses, sheave)
    for name, got, want in zip(twin._fields, twin, reference, strict=True):
        if isinstance(want, float):
            assert got == want, name
            continue
        assert isinstance(got, torch.Tensor) and isinstance(want, torch.Tensor), name
        assert got.dtype == want.dtype and got.shape == want.shape, name
        torch.testing.assert_close(got, want, rtol=rtol, atol=rtol * float(want.abs().max()))
