"""HPINN composition, motion smoothing, the F_n forms and the analytical baseline's fit."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import pytest
import torch

from hpinn.models import HPINN, AnalyticalModel, HPINNConfig, Normalisation, build_model
from hpinn.models._features import hold_padding, smooth_motion, smoothing_window
from hpinn.physics import dynamics
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.differentiate import differentiate
from tests.models._synthetic import Synthetic, make_cycles


def _cubic_batch(data: Synthetic) -> Synthetic:
    """The synthetic batch with cubic joint motion (exact derivatives): smoothing is exact."""
    b = data.batch
    t = torch.arange(b.steps, dtype=torch.float64) * float(b.dt[0])
    c = torch.tensor([[0.4, 0.05, -0.004, 2e-4], [9.0, 0.3, 0.02, -1e-3]], dtype=torch.float64)
    q = sum(c[:, k] * t.unsqueeze(-1) ** k for k in range(4))
    qd = sum(k * c[:, k] * t.unsqueeze(-1) ** (k - 1) for k in range(1, 4))
    qdd = 2 * c[:, 2] + 6 * c[:, 3] * t.unsqueeze(-1)
    expand = (b.batch_size, b.steps, 2)
    batch = replace(
        b, q=q.expand(expand).clone(), qd=qd.expand(expand).clone(), qdd=qdd.expand(expand)
    )
    return replace(data, batch=batch)


def test_smoothing_window_is_a_duration_and_fits_the_sequence() -> None:
    assert smoothing_window(2.0, 0.1, 120) == 21
    assert smoothing_window(2.0, 0.05, 120) == 41
    assert smoothing_window(2.0, 0.1, 12) == 11  # shrunk to the sequence
    assert smoothing_window(2.0, 0.1, 4) is None  # too short for a cubic fit
    assert smoothing_window(0.0, 0.1, 120) is None


def test_smooth_motion_keeps_clean_motion_and_removes_noise(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    clean = _cubic_batch(make_cycles(wk55, ore, steps=80)).batch
    # noise-free: within the central difference's O(Δt²) consistency error of the samples
    torch.testing.assert_close(smooth_motion(clean, 2.0).q, clean.q, rtol=1e-5, atol=1e-5)
    g = torch.Generator().manual_seed(0)
    noisy = replace(clean, q=clean.q * (1 + 0.1 * (2 * torch.rand(clean.q.shape, generator=g) - 1)))
    raw_error = (noisy.q - clean.q).square().mean()
    smoothed_error = (smooth_motion(noisy, 2.0).q - clean.q).square().mean()
    assert float(smoothed_error) < 0.05 * float(raw_error)


def test_smooth_motion_of_a_sequence_does_not_depend_on_the_batch(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    batch = make_cycles(wk55, ore, batch=3, steps=50).batch
    mask = batch.mask.clone()
    mask[1, 9:] = False  # a short window: its own, smaller smoothing window
    mixed = hold_padding(replace(batch, mask=mask))
    together = smooth_motion(mixed, 2.0)
    fields = ("q", "qd", "qdd", "depth", "dt", "mask", "motor_forces", "tangential_resistance",
              "normal_resistance", "loaded_mass", "clean_motor_forces")  # fmt: skip
    for i in range(3):
        one = replace(mixed, **{n: getattr(mixed, n)[i : i + 1] for n in fields})
        alone = smooth_motion(one, 2.0)
        n = int(mask[i].sum())
        # equal to float64 rounding: batched torch kernels may sum in a batch-dependent
        # order; mixing one window's samples into another's would differ by far more
        torch.testing.assert_close(together.q[i, :n], alone.q[0, :n], rtol=1e-10, atol=1e-10)
    assert not torch.equal(together.q[0], mixed.q[0])  # it did smooth


@pytest.fixture(scope="module")
def model_and_data(wk55: ShovelConfig, ore: MaterialConfig) -> tuple[HPINN, Synthetic]:
    torch.manual_seed(0)
    data = make_cycles(wk55, ore, steps=40)
    norm = Normalisation.from_batch(data.batch, wk55, ore)
    # no motion smoothing: these tests compare the model with the physics on the raw batch
    config = HPINNConfig(hidden=16, motion_smoothing=0.0)
    model = build_model("hpinn", config.to_dict(), wk55, ore, norm).double()
    assert isinstance(model, HPINN)
    return model.eval(), data


def test_rigid_load_dynamics_are_the_physics_with_the_learned_mass(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig
) -> None:
    model, data = model_and_data
    b = data.batch
    with torch.no_grad():
        out = model.evaluate(b)
    masses = dynamics.ShovelMasses.from_config(wk55, loaded_mass=out.loaded_mass)
    rate = differentiate(out.loaded_mass, b.dt, dim=1, mask=b.mask)
    expected = dynamics.inverse_dynamics(b.q, b.qd, b.qdd, masses, m_d_dot=rate)
    torch.testing.assert_close(out.dynamic_force, expected)
    torch.testing.assert_close(out.kinetic_energy, dynamics.kinetic_energy(b.q, b.qd, masses))
    assert bool((out.loaded_mass >= 0).all())
    # the motor forces are the dynamics minus the resistances, through Eq. 17 inverted
    motor = dynamics.motor_forces_from_generalized(
        b.q, out.dynamic_force - out.resistance_force, model.sheave
    )
    torch.testing.assert_close(out.hoist_force, motor.hoist)
    torch.testing.assert_close(out.crowd_force, motor.crowd)


def test_normal_resistance_forms(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    model, data = model_and_data
    with torch.no_grad():
        out = model.evaluate(data.batch)
    out_of_pile = data.batch.depth == 0
    assert bool(out_of_pile.any()) and bool((~out_of_pile).any())
    assert bool((out.normal_resistance[out_of_pile] == 0).all())
    ratio = out.normal_resistance[~out_of_pile] / out.tangential_resistance[~out_of_pile]
    assert bool((ratio > 0).all())  # softplus: F_n >= 0 along n̂
    scaled = HPINN(replace(model.config, normal_form="scaled"), wk55, ore, model.normalisation)
    scaled.load_state_dict(model.state_dict())
    with torch.no_grad():
        other = scaled.double().eval().evaluate(data.batch)
    assert bool((other.normal_resistance[out_of_pile] == 0).all())
    assert not torch.allclose(other.normal_resistance, out.normal_resistance)
    with pytest.raises(ValueError, match="form must be one of scaled, ratio, ratio\\+bearing"):
        HPINN(replace(model.config, normal_form="other"), wk55, ore, model.normalisation)  # type: ignore[arg-type]


def _bearing_model(shovel: ShovelConfig, material: MaterialConfig, k0: float, k1: float) -> tuple[
    HPINN, Synthetic
]:  # fmt: skip
    """An HPINN with ``normal_form="ratio+bearing"`` whose F_n head outputs the constants
    softplus(z) = k0, k1 (zero weights, biases softplus⁻¹(k)), on cycles of that shovel."""
    torch.manual_seed(0)
    data = make_cycles(shovel, material, steps=40)
    norm = Normalisation.from_batch(data.batch, shovel, material)
    config = HPINNConfig(hidden=16, motion_smoothing=0.0, normal_form="ratio+bearing")
    model = HPINN(config, shovel, material, norm).double().eval()
    inverse = [k + math.log(-math.expm1(-k)) for k in (k0, k1)]  # softplus⁻¹
    with torch.no_grad():
        model.normal.linear.weight.zero_()
        model.normal.linear.bias.copy_(torch.tensor(inverse, dtype=torch.float64))
    return model, data


def test_ratio_plus_bearing_is_the_cutting_part_plus_the_weight_of_the_column(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """normal_form="ratio+bearing": F_n = k0 F_t + k1 ω γ g L_d d (float64, the head at
    constants): zero out of the pile, and the bearing part independent of F_t (a material of
    another cohesion changes F_t, and only the first part of F_n)."""
    k0, k1 = 0.3, 0.45
    model, data = _bearing_model(wk55, ore, k0, k1)
    b = data.batch
    with torch.no_grad():
        out = model.evaluate(b)
    column = wk55.dipper_width * ore.density * wk55.gravity * wk55.dipper_length
    expected = k0 * out.tangential_resistance + k1 * column * b.depth
    torch.testing.assert_close(out.normal_resistance, expected, rtol=1e-12, atol=1e-9)
    out_of_pile = b.depth == 0
    assert bool(out_of_pile.any()) and bool((out.normal_resistance[out_of_pile] == 0).all())
    assert float((k1 * column * b.depth).max()) > 0.1 * float(out.normal_resistance.max())
    stiffer = replace(ore, cohesion=2.0 * ore.cohesion)
    with torch.no_grad():
        other = model.evaluate(b, stiffer)
    torch.testing.assert_close(
        other.normal_resistance - k0 * other.tangential_resistance,
        out.normal_resistance - k0 * out.tangential_resistance, rtol=1e-12, atol=1e-9,
    )  # fmt: skip
    assert not torch.allclose(other.tangential_resistance, out.tangential_resistance)
    with pytest.raises(ValueError, match="needs sign 'nonnegative'"):
        HPINN(replace(model.config, normal_sign="free"), wk55, ore, model.normalisation)


def test_cut_inputs_keep_the_joint_positions_out_of_the_normal_ratio(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """normal_inputs="cut": F_n/F_t is blind to a shift of ψ and r (the same cut elsewhere)."""
    model, data = model_and_data
    cut = HPINN(replace(model.config, normal_inputs="cut"), wk55, ore, model.normalisation)
    cut = cut.double().eval()
    assert cut.normal.lstm.input_size == model.normal.lstm.input_size - 2
    b = data.batch
    shifted = replace(b, q=b.q + torch.tensor([0.05, 0.4], dtype=b.q.dtype))
    inside = b.depth > 0

    def ratio(m: HPINN, batch: object) -> torch.Tensor:
        with torch.no_grad():
            out = m.evaluate(batch)  # type: ignore[arg-type]
        return (out.normal_resistance / out.tangential_resistance)[inside]

    torch.testing.assert_close(ratio(cut, shifted), ratio(cut, b), rtol=1e-12, atol=0)
    assert not torch.allclose(ratio(model, shifted), ratio(model, b), rtol=1e-6)
    with pytest.raises(ValueError, match="normal_inputs must be 'motion' or 'cut'"):
        replace(model.config, normal_inputs="all")  # type: ignore[arg-type]


def test_motion_smoothing_is_the_model_on_the_smoothed_batch(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    model, data = model_and_data
    smoothing = HPINN(replace(model.config, motion_smoothing=1.5), wk55, ore, model.normalisation)
    smoothing.load_state_dict(model.state_dict())
    smoothing = smoothing.double().eval()
    with torch.no_grad():
        direct = smoothing(data.batch)
        reference = model(smooth_motion(hold_padding(data.batch), 1.5))
        unsmoothed = model(data.batch)
    torch.testing.assert_close(direct.hoist_force, reference.hoist_force)
    assert not torch.allclose(direct.hoist_force, unsmoothed.hoist_force)
    with pytest.raises(ValueError, match="motion_smoothing must be >= 0"):
        replace(model.config, motion_smoothing=-1.0)


def test_analytical_fit_recovers_the_normal_ratio(wk55: ShovelConfig, ore: MaterialConfig) -> None:
    data = make_cycles(wk55, ore, steps=50, load="swept", normal_ratio=0.37)
    norm = Normalisation.from_batch(data.batch, wk55, ore)
    model = build_model("analytical", {"motion_smoothing": 0.0}, wk55, ore, norm).double()
    assert isinstance(model, AnalyticalModel)
    fit = model.fit(data.batch)  # the model's wedge search is coarser: forces agree to 1e-5
    assert fit.normal_ratio == pytest.approx(0.37, rel=1e-6)
    with torch.no_grad():
        pred = model(data.batch)
    assert data.batch.motor_forces is not None
    torch.testing.assert_close(
        pred.motor_forces, data.batch.motor_forces, rtol=1e-5, atol=1.0
    )  # cheaper model wedge search


def test_a_prepared_view_and_the_training_graph_give_the_plain_evaluation(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """Rows cut from one prepared view of the whole batch (motion terms and McKyes F_t
    computed once, as a training run does) give the loss and outputs of evaluating those rows
    alone, and so does the graph-building pass (the mass head shifted on its output)."""
    from hpinn.models._features import PreparedBatch
    from hpinn.train._model import model_loss, prepared_view

    model, data = model_and_data
    smoothing = HPINN(replace(model.config, motion_smoothing=1.5), wk55, ore, model.normalisation)
    smoothing.load_state_dict(model.state_dict())
    smoothing = smoothing.double().eval()
    view = prepared_view(smoothing, data.batch)
    assert isinstance(view, PreparedBatch) and view.tangential is not None
    rows = torch.tensor([2, 0])
    sub = data.batch.select(rows)
    with torch.no_grad():
        plain = smoothing.loss_and_prediction(sub)
        cut = model_loss(smoothing, view.select(rows), prepared=True)
    graph = smoothing.loss_and_prediction(sub)  # builds the graph: the training path
    assert graph[0].total.requires_grad
    for got in (cut, graph[0]):
        for key, value in plain[0].as_dict().items():
            assert got.as_dict()[key] == pytest.approx(value, rel=1e-10), key
    for name in ("hoist_force", "crowd_force", "loaded_mass", "normal_resistance"):
        torch.testing.assert_close(getattr(graph[1], name).detach(), getattr(plain[1], name))
    with torch.no_grad():  # a material override recomputes F_t from the view's motion
        heavy = replace(ore, density=1.2 * ore.density)
        other = smoothing.evaluate(view, heavy)
        direct = smoothing.evaluate(data.batch, heavy)
    torch.testing.assert_close(other.tangential_resistance, direct.tangential_resistance)
    assert not torch.allclose(other.tangential_resistance, view.tangential)


def test_out_of_pile_weight_scales_only_the_out_of_pile_share_of_j_d(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """J_d(w_o) = J_in + w_o J_out: affine in w_o, equal to Eq. 11 at w_o = 1, and blind to
    w_o when every sample is in the pile; J_e does not change."""
    model, data = model_and_data
    b = data.batch
    assert bool(((b.depth <= 0) & b.mask).any()) and bool(((b.depth > 0) & b.mask).any())

    def terms(w: float, batch: Any) -> tuple[float, float]:
        m = HPINN(replace(model.config, out_of_pile_weight=w), wk55, ore, model.normalisation)
        m.load_state_dict(model.state_dict())
        with torch.no_grad():
            loss, _ = m.double().eval().loss_and_prediction(batch)
        assert loss.data is not None and loss.energy is not None
        return float(loss.data), float(loss.energy)

    (j1, e1), (j3, e3), (j10, e10) = terms(1.0, b), terms(3.0, b), terms(10.0, b)
    with torch.no_grad():
        default, _ = model.double().eval().loss_and_prediction(b)
    assert default.data is not None
    assert j1 == pytest.approx(float(default.data), rel=1e-12)
    assert j3 > j1 * (1 + 1e-6)
    assert (j10 - j1) == pytest.approx(4.5 * (j3 - j1), rel=1e-9)
    assert e3 == pytest.approx(e1, rel=1e-12) and e10 == pytest.approx(e1, rel=1e-12)
    inside = replace(b, depth=b.depth.clamp(min=1e-3))
    assert terms(10.0, inside)[0] == pytest.approx(terms(1.0, inside)[0], rel=1e-12)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="out_of_pile_weight must be > 0"):
            replace(model.config, out_of_pile_weight=bad)


def test_loaded_mass_prior_is_the_squared_gap_to_the_swept_volume_mass(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """loaded_mass_prior ε: total = Eq. 15 + ε·mean((m̂_t − m_t^swept)/(γV_cap))², the prior
    computed from the swept volume of the nominal material (hpinn.physics.loading); off: no
    term. A model whose m̂_t were the swept-volume mass would have a zero prior: the prior of a
    shifted m̂_t grows with the square of the shift, checked against the closed form."""
    from hpinn.physics.loading import loaded_mass

    model, data = model_and_data
    b = data.batch
    eps = 0.7
    prior_model = HPINN(replace(model.config, loaded_mass_prior=eps), wk55, ore,
                        model.normalisation)  # fmt: skip
    prior_model.load_state_dict(model.state_dict())
    with torch.no_grad():
        plain, _ = model.double().eval().loss_and_prediction(b)
        with_prior, _ = prior_model.double().eval().loss_and_prediction(b)
        out = prior_model.evaluate(b)
    assert plain.mass_prior is None and with_prior.mass_prior is not None
    speed = torch.linalg.vector_norm(
        torch.stack(
            [
                (b.q[..., 1] + wk55.dipper_length) * b.qd[..., 0],
                b.qd[..., 1],
            ],
            -1,
        ),
        dim=-1,
    )  # |ṗ| = |((r + L_d) ψ̇, ṙ)| in the handle frame
    depth = torch.where(b.mask, b.depth, torch.zeros_like(b.depth))
    swept = loaded_mass(depth, speed, b.dt, width=wk55.dipper_width, density=ore.density,
                        capacity=wk55.dipper_capacity).mass  # fmt: skip
    gap = ((out.loaded_mass - swept) / (ore.density * wk55.dipper_capacity)).square()
    expected = gap[b.mask].mean()
    assert float(with_prior.mass_prior) > 0
    assert float(with_prior.mass_prior) == pytest.approx(float(expected), rel=1e-6)
    assert float(with_prior.total) == pytest.approx(
        float(plain.total) + eps * float(expected), rel=1e-9
    )
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError, match="loaded_mass_prior must be >= 0"):
            replace(model.config, loaded_mass_prior=bad)


def test_loaded_mass_prior_efficiency_scales_the_swept_volume_mass(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """loaded_mass_prior_efficiency e_p: the prior's mass is the swept volume at density e_p γ
    (capacity V_cap/e_p, the cap γ V_cap kept); e_p = 1 is the default prior to the bit; below
    the cap the prior is mean(((m̂_t − e_p m_t^swept)/(γ V_cap))²), checked in closed form."""
    from hpinn.physics.loading import loaded_mass

    model, data = model_and_data
    b = data.batch
    base = replace(model.config, loaded_mass_prior=1.0)
    assert HPINNConfig().loaded_mass_prior_efficiency == 1.0
    one = HPINN(replace(base, loaded_mass_prior_efficiency=1.0), wk55, ore, model.normalisation)
    default = HPINN(base, wk55, ore, model.normalisation)
    e_p = 0.8
    scaled = HPINN(replace(base, loaded_mass_prior_efficiency=e_p), wk55, ore,
                   model.normalisation)  # fmt: skip
    for m in (one, default, scaled):
        m.load_state_dict(model.state_dict())
        m.double().eval()
    with torch.no_grad():
        l_one, l_default, l_scaled = (m.loss(b) for m in (one, default, scaled))
        out = scaled.evaluate(b)
        held = scaled.prepared(b)
    assert l_one.mass_prior is not None and l_default.mass_prior is not None
    assert float(l_one.mass_prior) == float(l_default.mass_prior)
    assert held.terms is not None
    depth = torch.where(b.mask, b.depth, torch.zeros_like(b.depth))
    full = ore.density * wk55.dipper_capacity
    swept = loaded_mass(depth, held.terms.speed, b.dt, width=wk55.dipper_width,
                        density=ore.density, capacity=wk55.dipper_capacity).mass  # fmt: skip
    assert float(swept.max()) < 0.5 * full  # far below the cap: the prior's mass is e_p × swept
    expected = (((out.loaded_mass - e_p * swept) / full).square())[b.mask].mean()
    assert l_scaled.mass_prior is not None
    assert float(l_scaled.mass_prior) == pytest.approx(float(expected), rel=1e-6)
    assert float(l_scaled.mass_prior) != pytest.approx(float(l_one.mass_prior), rel=1e-3)
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="loaded_mass_prior_efficiency must be in"):
            replace(model.config, loaded_mass_prior_efficiency=bad)


@pytest.mark.parametrize(("dtype", "rtol"), [(torch.float64, 1e-11), (torch.float32, 2e-5)])
@pytest.mark.parametrize("padded", [False, True])
def test_inference_numpy_paths_give_the_tensor_path_outputs(
    wk55: ShovelConfig,
    ore: MaterialConfig,
    dtype: torch.dtype,
    rtol: float,
    padded: bool,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An inference pass on short windows (the service's single windows) runs the heads, the
    affine dynamics, the inputs' normalisation and the motor inversion in NumPy; every output
    equals the tensor path's (every NumPy path off: NUMPY_MAX_ELEMENTS = 0) to float rounding,
    with and without padding, and each NumPy twin is the path taken."""
    from hpinn.models import _extended_delan, _normal
    from hpinn.physics import _tensor

    torch.manual_seed(3)
    data = make_cycles(wk55, ore, batch=2, steps=50, seed=5)
    batch = data.batch
    if padded:  # the second window 9 samples shorter: padding paths
        mask = batch.mask.clone()
        mask[1, 41:] = False
        batch = replace(batch, mask=mask)
    norm = Normalisation.from_batch(data.batch, wk55, ore)
    model = build_model("hpinn", HPINNConfig().to_dict(), wk55, ore, norm).eval()
    with torch.no_grad():  # weights away from their initial values: the heads matter
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    model = model.to(dtype)
    batch = batch.to(dtype)
    taken: list[str] = []
    spied = [(_extended_delan, "sequential_numpy"), (_normal, "sequential_numpy")]
    for module, name in spied:
        original = getattr(module, name)

        def spy(*args: Any, _original: Any = original, _name: str = module.__name__) -> Any:
            taken.append(_name)
            return _original(*args)

        monkeypatch.setattr(module, name, spy)
    with torch.inference_mode():
        twin = model(batch)
        out_twin = model.evaluate(batch)
    assert sorted(set(taken)) == ["hpinn.models._extended_delan", "hpinn.models._normal"]
    taken.clear()
    monkeypatch.setattr(_tensor, "NUMPY_MAX_ELEMENTS", 0)
    with torch.inference_mode():
        reference = model(batch)
        out_ref = model.evaluate(batch)
    assert taken == []  # the reference took the tensor paths
    for name in ("hoist_force", "crowd_force", "tangential_resistance", "normal_resistance",
                 "kinetic_energy", "potential_energy", "loaded_mass"):  # fmt: skip
        got, want = getattr(twin, name), getattr(reference, name)
        assert got.dtype == dtype and got.shape == want.shape, name
        torch.testing.assert_close(got, want, rtol=rtol, atol=rtol * float(want.abs().max()))
    for name in ("dynamic_force", "resistance_force", "motor_force"):
        got, want = getattr(out_twin, name), getattr(out_ref, name)
        torch.testing.assert_close(got, want, rtol=rtol, atol=rtol * float(want.abs().max()))
    assert float(reference.loaded_mass.abs().max()) > 0  # a head that does something


@pytest.mark.parametrize("layers", [1, 2])
@pytest.mark.parametrize("shape", [(1, 120), (3, 50)])
def test_lstm_outputs_at_inference_equal_the_module_bit_for_bit(
    layers: int, shape: tuple[int, int]
) -> None:
    """lstm_outputs calls oneDNN's LSTM layer itself at float32 inference: the same output as
    nn.LSTM (torch.lstm's own oneDNN path) bit for bit, one window or a batch; float64 and
    the training graph keep torch.lstm."""
    from hpinn.models._nets import lstm_outputs

    torch.manual_seed(layers)
    lstm = torch.nn.LSTM(7, 64, num_layers=layers, batch_first=True).eval()
    x = torch.randn(*shape, 7)
    with torch.inference_mode():
        got, want = lstm_outputs(lstm, x), lstm(x)[0]
        assert torch.equal(got, want)
        lstm64 = lstm.double()
        torch.testing.assert_close(lstm_outputs(lstm64, x.double()), lstm64(x.double())[0])
    lstm = lstm.float().train()
    graph = lstm_outputs(lstm, x)
    assert graph.requires_grad
    torch.testing.assert_close(graph.detach(), want)


def test_numpy_heads_follow_changes_of_the_weights() -> None:
    """sequential_numpy (the heads' NumPy path) equals the module, also after the weights or
    the bias change in place (an optimiser step) or the module changes dtype (new tensors)."""
    from hpinn.models._nets import sequential_numpy

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(8, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    x = torch.randn(3, 5, 8)
    with torch.no_grad():
        for change in ("none", "weight", "bias", "float64"):
            if change == "weight":
                net[0].weight.add_(0.5)
            elif change == "bias":
                net[2].bias.add_(1.0)
            elif change == "float64":
                net = net.double()
                x = x.double()
            got, want = sequential_numpy(net, x.numpy()), net(x).numpy()
            assert got.dtype == want.dtype, change
            assert abs(got - want).max() <= 1e-6 * abs(want).max(), change
    with torch.inference_mode():  # inference tensors (no version counter): not cached
        made = torch.nn.Sequential(torch.nn.Linear(8, 1))
        x = torch.randn(3, 5, 8)
        first = sequential_numpy(made, x.numpy())
        made[0].weight.add_(1.0)
        assert abs(sequential_numpy(made, x.numpy()) - made(x).numpy()).max() <= 1e-5
        assert abs(first - made(x).numpy()).max() > 0.1


def test_tangential_correction_starts_at_mckyes_and_stays_within_its_bound(
    model_and_data: tuple[HPINN, Synthetic], wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """tangential_correction b: F_t = k F_t^McKyes with k = 1 + b tanh(z) from a causal LSTM
    over the cut inputs; k = 1 at initialisation (the model is the plain one), k ∈ (1 − b,
    1 + b) whatever the weights, F_n's ratio form and the motor forces use the corrected F_t,
    and the prior adds ε mean_{d>0}(k − 1)²; off (b = 0): no module, no new state."""
    from hpinn.physics.correction import correction_prior

    model, data = model_and_data
    b = data.batch
    cfg = replace(model.config, tangential_correction=0.4, tangential_correction_prior=2.0)
    corrected = HPINN(cfg, wk55, ore, model.normalisation).double().eval()
    missing = corrected.load_state_dict(model.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("tangential_correction.") for k in missing)
    assert not any(k.startswith("tangential_correction") for k in model.state_dict())
    with torch.no_grad():
        plain = model.evaluate(b)
        start = corrected.evaluate(b)
    assert plain.tangential_factor is None and start.tangential_factor is not None
    assert bool((start.tangential_factor == 1.0).all())
    torch.testing.assert_close(start.tangential_resistance, plain.tangential_resistance)
    torch.testing.assert_close(start.hoist_force, plain.hoist_force)
    net = corrected.tangential_correction
    assert net is not None
    with torch.no_grad():  # a trained-looking correction: large output weights
        net.linear.weight.normal_(0.0, 30.0, generator=torch.Generator().manual_seed(1))
        net.linear.bias.fill_(0.5)
        out = corrected.evaluate(b)
        loss, _ = corrected.loss_and_prediction(b)
    k = out.tangential_factor
    assert k is not None
    assert bool((k >= 0.6).all()) and bool((k <= 1.4).all()) and float((k - 1).abs().max()) > 0.1
    torch.testing.assert_close(out.tangential_resistance, k * plain.tangential_resistance)
    ratio = torch.where(
        out.tangential_resistance > 0,
        out.normal_resistance / out.tangential_resistance.clamp(min=1e-9),
        0.0,
    )
    base = torch.where(
        plain.tangential_resistance > 0,
        plain.normal_resistance / plain.tangential_resistance.clamp(min=1e-9),
        0.0,
    )
    torch.testing.assert_close(ratio, base)  # same F_n network: F_n scales with F_t
    assert not torch.allclose(out.hoist_force, plain.hoist_force)
    expected = correction_prior(k, b.depth, b.mask)
    assert loss.correction_prior is not None and float(expected) > 0
    assert float(loss.correction_prior) == pytest.approx(float(expected), rel=1e-12)
    no_prior = HPINN(replace(cfg, tangential_correction_prior=0.0), wk55, ore, model.normalisation)
    no_prior.load_state_dict(corrected.state_dict())
    with torch.no_grad():
        loss0, _ = no_prior.double().eval().loss_and_prediction(b)
    assert loss0.correction_prior is None
    assert float(loss.total) == pytest.approx(float(loss0.total) + 2.0 * float(expected), rel=1e-9)
    assert HPINNConfig.from_dict(cfg.to_dict()) == cfg
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="tangential_correction must be in"):
            replace(model.config, tangential_correction=bad)
