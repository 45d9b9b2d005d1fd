"""Each loss term: ≈ 0 on the ground truth, non-zero when the physics is wrong, gradient reach."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from torch import Tensor, nn

from hpinn.models import (
    HPINN,
    DeLaNLoadModel,
    HPINNConfig,
    LSTMForceModel,
    Normalisation,
    build_model,
    energy_loss,
    history_euler_lagrange,
    lagrangian_loss,
    masked_mean,
    supervised_force_loss,
    total_loss,
    weight_regulariser,
)
from hpinn.models._features import masked_time_derivative
from hpinn.physics import dynamics
from hpinn.physics.config import MaterialConfig, ShovelConfig
from tests.models._synthetic import Synthetic, make_cycles


def _truth_terms(shovel: ShovelConfig, data: Synthetic) -> tuple[Tensor, Tensor, Tensor]:
    """(Q_dyn from the history-dependent Lagrange form on the TRUE H, V; τ_M; q̇)."""
    b = data.batch
    assert b.loaded_mass is not None and b.motor_forces is not None
    assert b.tangential_resistance is not None and b.normal_resistance is not None
    masses = dynamics.ShovelMasses.from_config(shovel, loaded_mass=b.loaded_mass)
    r = b.q[..., 1]
    H = dynamics.mass_matrix(r, masses.handle_mass, masses.handle_length, masses.dipper_mass,
                             masses.dipper_length)  # fmt: skip
    d_io = dynamics.inertia_derivative(
        r, masses.handle_mass, masses.handle_length, masses.dipper_mass, masses.dipper_length
    )
    dH = torch.zeros(*H.shape, 2, dtype=H.dtype)
    dH[..., 0, 0, 1] = d_io  # only I_O depends on q, through r
    V = dynamics.potential_energy(b.q, masses)
    dV = dynamics.gravity_torque(b.q, masses)
    q_dyn = history_euler_lagrange(H, dH, V, dV, b.qd, b.qdd, b.dt, b.mask).tau
    q_motor = dynamics.motor_generalized_force(
        b.q, b.motor_forces[..., 0], b.motor_forces[..., 1], (shovel.sheave_x, shovel.sheave_y)
    )
    q_res = dynamics.resistance_generalized_force(
        b.q, b.qd, b.tangential_resistance, b.normal_resistance, shovel.dipper_length
    )
    return q_dyn, q_motor + q_res, b.qd


def test_history_lagrange_form_reproduces_growing_load_dynamics(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    data = make_cycles(wk55, ore, steps=120, dt=0.05)
    b = data.batch
    assert b.loaded_mass is not None
    q_dyn, _, _ = _truth_terms(wk55, data)
    masses = dynamics.ShovelMasses.from_config(wk55, loaded_mass=b.loaded_mass)
    exact = dynamics.inverse_dynamics(b.q, b.qd, b.qdd, masses, m_d_dot=data.loaded_mass_rate)
    scale = exact.abs().amax(dim=(0, 1))
    error = ((q_dyn - exact).abs() / scale).max()
    # Without the load growth (ṁ_t = 0) the force differs far more than the differentiator's error.
    no_growth = dynamics.inverse_dynamics(b.q, b.qd, b.qdd, masses)
    growth_effect = ((no_growth - exact).abs() / scale).max()
    assert float(error) < 1e-4, float(error)
    assert float(growth_effect) > 100 * float(error)


def test_data_and_energy_losses_vanish_on_truth(wk55: ShovelConfig, ore: MaterialConfig) -> None:
    data = make_cycles(wk55, ore, steps=120, dt=0.05)
    norm = Normalisation.from_batch(data.batch, wk55, ore)
    q_dyn, tau_m, qd = _truth_terms(wk55, data)
    mask = data.batch.mask
    scale = torch.tensor(norm.generalized_scale, dtype=torch.float64)
    power = torch.tensor(norm.power_scale, dtype=torch.float64)
    j_d = lagrangian_loss(q_dyn, tau_m, scale, mask)
    j_e = energy_loss(qd, q_dyn, tau_m, power, mask)
    assert float(j_d) < 1e-8
    assert float(j_e) < 1e-8
    # A wrong dynamic part (load forgotten) is not ≈ 0: the tests can fail.
    b = data.batch
    rigid = dynamics.inverse_dynamics(b.q, b.qd, b.qdd, dynamics.ShovelMasses.from_config(wk55))
    assert float(lagrangian_loss(rigid, tau_m, scale, mask)) > 1e-3
    assert float(energy_loss(qd, rigid, tau_m, power, mask)) > 1e-3


def test_printed_energy_balance_is_wrong_with_a_growing_load(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """Eq. 13 as printed (Ṫ + V̇ = τ_M·q̇) fails while the dipper fills (erratum 7); ours holds."""
    data = make_cycles(wk55, ore, steps=120, dt=0.05)
    b = data.batch
    assert b.loaded_mass is not None
    norm = Normalisation.from_batch(b, wk55, ore)
    power_scale = torch.tensor(norm.power_scale, dtype=torch.float64)
    q_dyn, tau_m, qd = _truth_terms(wk55, data)
    masses = dynamics.ShovelMasses.from_config(wk55, loaded_mass=b.loaded_mass)
    energy = dynamics.kinetic_energy(b.q, b.qd, masses) + dynamics.potential_energy(b.q, masses)
    printed = masked_time_derivative(energy, b.dt, b.mask) - (tau_m * qd).sum(-1)
    printed_loss = masked_mean((printed / power_scale).square(), b.mask)
    ours = energy_loss(qd, q_dyn, tau_m, power_scale, b.mask)
    assert float(printed_loss) > 1e4 * float(ours)


def test_energy_loss_is_blind_to_the_normal_force(wk55: ShovelConfig, ore: MaterialConfig) -> None:
    """F_n does no work, so J_e cannot see it — while J_d can (that makes F_n identifiable)."""
    data = make_cycles(wk55, ore, steps=120, dt=0.05)
    b = data.batch
    assert b.tangential_resistance is not None and b.normal_resistance is not None
    norm = Normalisation.from_batch(b, wk55, ore)
    q_dyn, tau_m, qd = _truth_terms(wk55, data)
    without_fn = tau_m - dynamics.resistance_generalized_force(
        b.q, b.qd, torch.zeros_like(b.normal_resistance), b.normal_resistance, wk55.dipper_length
    )
    scale = torch.tensor(norm.generalized_scale, dtype=torch.float64)
    power = torch.tensor(norm.power_scale, dtype=torch.float64)
    assert float(energy_loss(qd, q_dyn, without_fn, power, b.mask)) < 1e-8
    with_fn = lagrangian_loss(q_dyn, tau_m, scale, b.mask)
    assert float(lagrangian_loss(q_dyn, without_fn, scale, b.mask)) > 1e3 * float(with_fn)


def test_padding_never_contributes() -> None:
    values = torch.tensor([[1.0, 2.0, float("nan")], [3.0, float("inf"), 0.0]], requires_grad=True)
    mask = torch.tensor([[True, True, False], [True, False, False]])
    mean = masked_mean(values, mask)
    assert float(mean.detach()) == pytest.approx(2.0)
    mean.backward()
    assert values.grad is not None and bool(torch.isfinite(values.grad).all())
    with pytest.raises(ValueError, match="mask"):
        masked_mean(values, torch.zeros_like(mask))
    pred = torch.zeros(1, 3, 2)
    target = torch.tensor([[[1.0, 1.0], [2.0, 2.0], [float("nan"), 5.0]]])
    loss = supervised_force_loss(pred, target, torch.zeros(2), torch.ones(2), mask[:1])
    assert float(loss) == pytest.approx((2.0 + 8.0) / 2)


def test_weight_regulariser_is_a_tensor_with_gradient() -> None:
    net = nn.Linear(3, 2)
    reg = weight_regulariser(net.parameters(), 0.5)
    expected = 0.5 * sum(float(p.detach().square().sum()) for p in net.parameters())
    assert float(reg.detach()) == pytest.approx(expected)
    reg.backward()
    for p in net.parameters():
        assert p.grad is not None
        torch.testing.assert_close(p.grad, p.detach())  # d(½ Σw²)/dw = w
    assert float(
        total_loss(torch.tensor(1.0), torch.tensor(2.0), reg.detach(), alpha=2, eta=3)
    ) == (pytest.approx(8.0 + expected))


def _grads(model: nn.Module, loss: Tensor) -> dict[str, float]:
    model.zero_grad()
    loss.backward(retain_graph=True)
    return {
        name: 0.0 if p.grad is None else float(p.grad.abs().max())
        for name, p in model.named_parameters()
    }


@pytest.fixture(scope="module")
def hpinn_model(wk55: ShovelConfig, ore: MaterialConfig) -> tuple[HPINN, Synthetic]:
    torch.manual_seed(0)
    data = make_cycles(wk55, ore, steps=40)
    norm = Normalisation.from_batch(data.batch, wk55, ore)
    config = HPINNConfig(hidden=16, learn_material=True, regulariser=1e-6)
    model = build_model("hpinn", config.to_dict(), wk55, ore, norm).double()
    assert isinstance(model, HPINN)
    return model, data


def test_data_loss_reaches_every_parameter(hpinn_model: tuple[HPINN, Synthetic]) -> None:
    model, data = hpinn_model
    grads = _grads(model, model.loss(data.batch).data)  # type: ignore[arg-type]
    missing = [name for name, g in grads.items() if not g > 0]
    assert not missing, missing


def test_energy_loss_reaches_the_dynamics_but_not_the_normal_force(
    hpinn_model: tuple[HPINN, Synthetic],
) -> None:
    model, data = hpinn_model
    terms = model.loss(data.batch)
    assert terms.energy is not None
    grads = _grads(model, terms.energy)
    dynamic = {n: g for n, g in grads.items() if n.startswith(("delan.", "tangential."))}
    normal = {n: g for n, g in grads.items() if n.startswith("normal.")}
    assert dynamic and normal
    missing = [name for name, g in dynamic.items() if not g > 0]
    assert not missing, missing
    # F_n has no power: its network gets no gradient from J_e (up to rounding).
    assert max(normal.values()) < 1e-9 * max(dynamic.values())


def test_regulariser_and_total_reach_every_parameter(
    hpinn_model: tuple[HPINN, Synthetic],
) -> None:
    model, data = hpinn_model
    terms = model.loss(data.batch)
    assert terms.regulariser is not None
    _grads(model, terms.regulariser)
    for name, p in model.named_parameters():  # d(λΣw²)/dw = 2λw, for every parameter
        assert p.grad is not None, name
        torch.testing.assert_close(p.grad, 2e-6 * p.detach(), msg=name)
    grads = _grads(model, terms.total)
    assert all(g > 0 for g in grads.values()), grads
    names = set(terms.as_dict())
    assert names == {"total", "data", "energy", "regulariser"}
    expected = terms.data + terms.energy + terms.regulariser  # type: ignore[operator]
    assert float(terms.total.detach()) == pytest.approx(float(expected.detach()))


def test_supervised_term_is_optional_and_named(
    hpinn_model: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    model, data = hpinn_model
    config = replace(model.config, supervised=0.5)
    other = HPINN(config, wk55, ore, model.normalisation).double()
    other.load_state_dict(model.state_dict())
    terms = other.loss(data.batch)
    assert terms.supervised is not None and float(terms.supervised.detach()) > 0
    base = model.loss(data.batch)
    assert float(terms.total.detach()) == pytest.approx(
        float(base.total.detach()) + 0.5 * float(terms.supervised.detach())
    )


@pytest.mark.parametrize("kind", ["lstm", "delan"])
def test_baseline_losses_reach_every_parameter(
    kind: str, wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    torch.manual_seed(0)
    data = make_cycles(wk55, ore, steps=30)
    norm = Normalisation.from_batch(data.batch, wk55, ore)
    model = build_model(kind, {"hidden": 8}, wk55, ore, norm).double()
    assert isinstance(model, LSTMForceModel | DeLaNLoadModel)
    terms = model.loss(data.batch)
    grads = _grads(model, terms.total)
    assert all(g > 0 for g in grads.values()), grads
    assert all(math.isfinite(v) for v in terms.as_dict().values())


@pytest.mark.parametrize("training", [False, True])
def test_lstm_outputs_equal_the_module_call(training: bool) -> None:
    """The models' direct call of the fused LSTM kernel gives the module's h, bit for bit, and
    the same gradients."""
    from hpinn.models._nets import lstm_outputs

    torch.manual_seed(0)
    lstm = torch.nn.LSTM(7, 16, 2, batch_first=True).train(training)
    x = torch.randn(3, 25, 7, requires_grad=True)
    got, want = lstm_outputs(lstm, x), lstm(x)[0]
    assert torch.equal(got, want)
    g1 = torch.autograd.grad(got.square().sum(), [x, *lstm.parameters()])
    g2 = torch.autograd.grad(want.square().sum(), [x, *lstm.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(g1, g2, strict=True))
    with pytest.raises(ValueError, match="batch-first"):
        lstm_outputs(torch.nn.LSTM(7, 16, 1), x)
