"""McKyes trial wedge: minimisation, closed-form references, admissibility, errata 2-3."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import pytest
import torch

from hpinn.physics.config import MaterialConfig, load_material
from hpinn.physics.soil import (
    TrialWedgeSearch,
    admissible_failure_angle_max,
    mckyes_factors,
    mckyes_forces_at,
    mckyes_resistance,
)

F64 = torch.float64
WIDTH = 4.34


def _material(
    beta_deg: float, delta_deg: float, phi_deg: float, cohesion: float = 7000.0
) -> MaterialConfig:
    return MaterialConfig(
        name="test",
        density=1800.0,
        cohesion=cohesion,
        internal_friction=math.radians(phi_deg),
        external_friction=math.radians(delta_deg),
        cutting_angle=math.radians(beta_deg),
    )


MATERIALS = [
    load_material("ore"),
    _material(30.0, 10.0, 40.0),
    _material(60.0, 25.0, 30.0, cohesion=0.0),
    _material(100.0, 30.0, 40.0, cohesion=2e4),  # steep blade: ρ_max = 10°
    _material(20.0, 5.0, 25.0, cohesion=500.0),  # ρ_max = π/2
]


def _golden_min(
    f: Callable[[float], float], lo: float, hi: float, iters: int = 200
) -> tuple[float, float]:
    """Golden-section search of a unimodal f on [lo, hi] (independent of the module's grid)."""
    inv = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    c, d = b - inv * (b - a), a + inv * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iters):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - inv * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + inv * (b - a)
            fd = f(d)
    x = 0.5 * (a + b)
    return x, f(x)


def _total_at(material: MaterialConfig, depth: float, speed: float) -> Callable[[float], float]:
    def f(rho: float) -> float:
        out = mckyes_forces_at(
            torch.tensor(rho, dtype=F64),
            torch.tensor(depth, dtype=F64),
            torch.tensor(speed, dtype=F64),
            material,
            WIDTH,
        )
        return float(out.total)

    return f


@pytest.mark.parametrize(
    "material", MATERIALS, ids=lambda m: f"beta{math.degrees(m.cutting_angle):.0f}"
)
def test_trial_wedge_reaches_the_exact_minimum(material: MaterialConfig) -> None:
    rho_max = admissible_failure_angle_max(material)
    depths = [0.05, 0.4, 1.0, 2.5]
    speeds = [0.0, 0.5, 1.5, 3.0]
    out = mckyes_resistance(
        torch.tensor(depths, dtype=F64), torch.tensor(speeds, dtype=F64), material, WIDTH
    )
    for i, (d, v) in enumerate(zip(depths, speeds, strict=True)):
        f = _total_at(material, d, v)
        # coarse scan to bracket the global minimum, then golden section
        # (the admissible range is searched on [1e-6, 1 - 1e-6] · ρ_max, ends included)
        scan = [rho_max * 1e-6] + [rho_max * (k + 0.5) / 400 for k in range(400)]
        scan.append(rho_max * (1 - 1e-6))
        rho_scan = torch.tensor(scan, dtype=F64)
        values = mckyes_forces_at(
            rho_scan, torch.full_like(rho_scan, d), torch.full_like(rho_scan, v), material, WIDTH
        ).total
        k = int(values.argmin())
        lo, hi = scan[max(k - 1, 0)], scan[min(k + 1, len(scan) - 1)]
        rho_star, f_star = _golden_min(f, lo, hi)
        total = float(out.total[i])
        assert total >= f_star * (1 - 1e-12)  # never below the true minimum
        assert total <= f_star * (1 + 1e-8)  # soft-min within 1e-8 of the hard minimum
        assert float(out.failure_angle[i]) == pytest.approx(rho_star, abs=2e-3)


@pytest.mark.parametrize(
    "material", MATERIALS, ids=lambda m: f"beta{math.degrees(m.cutting_angle):.0f}"
)
def test_minimised_force_is_below_the_closed_form_references(material: MaterialConfig) -> None:
    beta, delta, phi = (
        material.cutting_angle,
        material.external_friction,
        material.internal_friction,
    )
    references = [(math.pi - beta - delta - phi) / 2, math.pi / 4 - phi / 2]
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(64, dtype=F64, generator=g) * 3
    speed = torch.rand(64, dtype=F64, generator=g) * 2
    out = mckyes_resistance(depth, speed, material, WIDTH)
    for rho_ref in references:
        if not 0 < rho_ref < admissible_failure_angle_max(material):
            continue
        ref = mckyes_forces_at(torch.full_like(depth, rho_ref), depth, speed, material, WIDTH)
        assert bool((out.total <= ref.total * (1 + 1e-12)).all())


@pytest.mark.parametrize(
    ("beta", "delta", "phi"), [(45, 20, 35), (30, 10, 40), (60, 25, 30), (100, 30, 40)]
)
def test_n_c_minimiser_is_the_closed_form(beta: float, delta: float, phi: float) -> None:
    b, dl, ph = math.radians(beta), math.radians(delta), math.radians(phi)
    closed = (math.pi - b - dl - ph) / 2
    # 1) a scalar minimiser on N_c alone
    rho_star, _ = _golden_min(
        lambda rho: float(mckyes_factors(torch.tensor(rho, dtype=F64), b, dl, ph).n_c),
        1e-6,
        min(math.pi / 2, math.pi - b - dl - ph) - 1e-6,
    )
    assert rho_star == pytest.approx(closed, abs=1e-7)
    # 2) the module's trial-wedge search when cohesion dominates (γ g d ≪ c, v = 0)
    material = _material(beta, delta, phi, cohesion=1e6)
    material = replace(material, density=1e-3)
    out = mckyes_resistance(
        torch.tensor([1e-3, 1e-2], dtype=F64), torch.zeros(2, dtype=F64), material, WIDTH
    )
    torch.testing.assert_close(
        out.failure_angle, torch.full((2,), closed, dtype=F64), rtol=0, atol=1e-5
    )


def test_n_factors_match_their_simplified_closed_forms() -> None:
    """N_c = cos φ/(sin ρ sin(β+δ+ρ+φ)), N_a = cos φ/(sin(β+δ+ρ+φ)(cos ρ + sin ρ cot β)).

    The second is erratum 2's McKyes N_a, simplified by hand.
    """
    b, dl, ph = math.radians(45), math.radians(20), math.radians(35)
    rho = torch.linspace(0.1, 1.3, 13, dtype=F64)
    f = mckyes_factors(rho, b, dl, ph)
    s = torch.sin(b + dl + rho + ph)
    torch.testing.assert_close(f.n_c, math.cos(ph) / (torch.sin(rho) * s))
    torch.testing.assert_close(
        f.n_a, math.cos(ph) / (s * (torch.cos(rho) + torch.sin(rho) / math.tan(b)))
    )
    torch.testing.assert_close(f.e_n, s / torch.sin(rho + ph))
    torch.testing.assert_close(
        f.n_gamma, 0.5 * (1 / math.tan(b) + 1 / torch.tan(rho)) * torch.sin(rho + ph) / s
    )
    # the printed N_a denominator [1 + tan ρ cot β / E_N] differs
    printed = (torch.tan(rho) + 1 / torch.tan(rho + ph)) / (
        1 + torch.tan(rho) / math.tan(b) / f.e_n
    )
    assert float((printed - f.n_a).abs().max()) > 0.1


def test_inadmissible_wedges_are_flagged_and_never_chosen() -> None:
    material = _material(100.0, 30.0, 40.0, cohesion=2e4)
    b, dl, ph = material.cutting_angle, material.external_friction, material.internal_friction
    rho_max = admissible_failure_angle_max(material)
    assert rho_max == pytest.approx(math.radians(10.0))
    rho = torch.linspace(0.001, 1.55, 400, dtype=F64)
    f = mckyes_factors(rho, b, dl, ph)
    assert bool(f.admissible[rho < rho_max - 1e-9].all())
    assert not bool(f.admissible[rho > rho_max + 1e-9].any())
    # beyond ρ_max the raw formulas go negative: a plain minimum over all ρ would be nonsense
    raw = mckyes_forces_at(rho, torch.ones_like(rho), torch.ones_like(rho), material, WIDTH)
    assert float(raw.total.min()) < 0
    g = torch.Generator().manual_seed(1)
    depth = torch.rand(200, dtype=F64, generator=g) * 3
    speed = torch.rand(200, dtype=F64, generator=g) * 3
    out = mckyes_resistance(depth, speed, material, WIDTH)
    assert bool((out.failure_angle < rho_max).all()) and bool((out.failure_angle > 0).all())
    assert bool(mckyes_factors(out.failure_angle, b, dl, ph).admissible.all())
    assert bool((out.total >= 0).all())


def test_velocity_term_equals_the_inertia_term_and_total_is_the_sum() -> None:
    material = load_material("ore")
    depth = torch.tensor([0.3, 1.2], dtype=F64)
    speed = torch.tensor([0.7, 1.9], dtype=F64)
    out = mckyes_resistance(depth, speed, material, WIDTH)
    f = mckyes_factors(
        out.failure_angle,
        material.cutting_angle,
        material.external_friction,
        material.internal_friction,
    )
    torch.testing.assert_close(out.velocity, WIDTH * material.density * speed**2 * depth * f.n_a)
    torch.testing.assert_close(out.total, out.cutting + out.velocity + out.surcharge)


def test_surcharge_erratum_3_units_and_scaling() -> None:
    """F_s ∝ γ g d³ (N), independent of ω, unlike the printed Eq. 5 (∝ d³/ω, N/m)."""
    material = load_material("ore")
    rho = torch.tensor(0.7, dtype=F64)
    one = mckyes_forces_at(
        rho, torch.tensor(1.0, dtype=F64), torch.tensor(0.0, dtype=F64), material, WIDTH
    )
    two = mckyes_forces_at(
        rho, torch.tensor(2.0, dtype=F64), torch.tensor(0.0, dtype=F64), material, WIDTH
    )
    wide = mckyes_forces_at(
        rho, torch.tensor(1.0, dtype=F64), torch.tensor(0.0, dtype=F64), material, 2 * WIDTH
    )
    assert float(two.surcharge / one.surcharge) == pytest.approx(8.0)
    assert float(wide.surcharge) == pytest.approx(float(one.surcharge))
    b, dl, ph = material.cutting_angle, material.external_friction, material.internal_friction
    cot_b, cot_r = 1 / math.tan(b), 1 / math.tan(0.7)
    expected = (
        2
        * material.density
        * 9.81
        * (cot_b + cot_r)
        * math.sin(b + dl)
        * math.sqrt(cot_r**2 + cot_b * cot_r)
    ) / (3 * math.sin(b + 0.7 + ph + dl))
    assert float(one.surcharge) == pytest.approx(expected, rel=1e-12)


def test_zero_depth_gives_zero_force_with_finite_gradients() -> None:
    material = load_material("ore")
    depth = torch.tensor([0.0, -0.5, 0.0], dtype=F64, requires_grad=True)
    speed = torch.tensor([1.0, 1.0, 0.0], dtype=F64, requires_grad=True)
    out = mckyes_resistance(depth, speed, material, WIDTH)
    assert float(out.total.detach().abs().max()) == 0.0
    assert bool(torch.isfinite(out.failure_angle).all())
    grad_d, grad_v = torch.autograd.grad(out.total.sum(), (depth, speed))
    assert bool(torch.isfinite(grad_d).all()) and bool(torch.isfinite(grad_v).all())
    assert float(grad_d[0]) > 0  # entering the pile raises the force
    assert float(grad_d[1]) == 0.0  # out of the pile


def test_gradient_is_the_envelope_derivative() -> None:
    material = load_material("ore")
    depth = torch.tensor([0.8], dtype=F64, requires_grad=True)
    speed = torch.tensor([1.1], dtype=F64)
    (grad,) = torch.autograd.grad(
        mckyes_resistance(depth, speed, material, WIDTH).total.sum(), depth
    )
    h = 1e-5
    plus = mckyes_resistance(depth.detach() + h, speed, material, WIDTH).total
    minus = mckyes_resistance(depth.detach() - h, speed, material, WIDTH).total
    assert float(grad[0]) == pytest.approx(float((plus - minus)[0] / (2 * h)), rel=1e-6)


def test_float32_and_search_settings() -> None:
    material = load_material("ore")
    depth = torch.linspace(0.0, 2.5, 11, dtype=F64)
    speed = torch.linspace(0.1, 1.5, 11, dtype=F64)
    ref = mckyes_resistance(depth, speed, material, WIDTH)
    low = mckyes_resistance(depth.float(), speed.float(), material, WIDTH)
    assert low.total.dtype == torch.float32
    torch.testing.assert_close(low.total.double(), ref.total, rtol=1e-5, atol=1e-2)
    coarse = mckyes_resistance(
        depth, speed, material, WIDTH, search=TrialWedgeSearch(coarse_points=16, refinements=3)
    )
    torch.testing.assert_close(coarse.total, ref.total, rtol=1e-8, atol=1e-9)
    with pytest.raises(ValueError, match="fine_points"):
        TrialWedgeSearch(fine_points=4)


def test_forces_are_differentiable_in_tensor_material_parameters() -> None:
    """A stand-in material with tensor parameters (MaterialParameters) gives exact gradients."""
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class TensorMaterial:
        density: torch.Tensor
        cohesion: torch.Tensor
        internal_friction: torch.Tensor
        external_friction: torch.Tensor
        cutting_angle: torch.Tensor

    ore = load_material("ore")
    keys = ("density", "cohesion", "internal_friction", "external_friction", "cutting_angle")
    params = [torch.tensor(getattr(ore, k), dtype=F64, requires_grad=True) for k in keys]
    rho, depth, speed = (torch.tensor(x, dtype=F64) for x in (0.7, 0.9, 1.2))
    out = mckyes_forces_at(rho, depth, speed, TensorMaterial(*params), WIDTH)
    grads = torch.autograd.grad(out.total, params)
    torch.testing.assert_close(out.total, mckyes_forces_at(rho, depth, speed, ore, WIDTH).total)
    for k, grad in zip(keys, grads, strict=True):
        h = 1e-6 * max(abs(getattr(ore, k)), 1.0)
        plus = mckyes_forces_at(rho, depth, speed, replace(ore, **{k: getattr(ore, k) + h}), WIDTH)
        minus = mckyes_forces_at(rho, depth, speed, replace(ore, **{k: getattr(ore, k) - h}), WIDTH)
        numeric = float((plus.total - minus.total) / (2 * h))
        assert float(grad) == pytest.approx(numeric, rel=1e-6), k


def test_cached_wedge_table_equals_the_direct_search() -> None:
    """The search by the cached per-material table (float angles) picks the wedges of the
    direct search (angles as tensors: no cache), float64, random depths and speeds."""
    from dataclasses import dataclass

    material = load_material("ore")

    @dataclass(frozen=True)
    class TensorAngles:
        name: str
        density: float
        cohesion: float
        internal_friction: torch.Tensor
        external_friction: torch.Tensor
        cutting_angle: torch.Tensor

    direct = TensorAngles(
        "ore", material.density, material.cohesion,
        *(torch.tensor(getattr(material, k), dtype=F64)
          for k in ("internal_friction", "external_friction", "cutting_angle")),
    )  # fmt: skip
    g = torch.Generator().manual_seed(4)
    depth = torch.rand(300, dtype=F64, generator=g) * 3
    speed = torch.rand(300, dtype=F64, generator=g) * 2
    depth[:10] = 0.0
    cached = mckyes_resistance(depth, speed, material, WIDTH)
    searched = mckyes_resistance(depth, speed, direct, WIDTH)  # type: ignore[arg-type]
    torch.testing.assert_close(cached.failure_angle, searched.failure_angle, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(cached.total, searched.total, rtol=1e-12, atol=1e-9)


def test_total_in_the_search_form_equals_the_sum_of_the_components() -> None:
    """mckyes_total (F_t = d · basis · factors at ρ̂) is F_c + F_v + F_s of
    mckyes_resistance, value and gradient in d and v, float64, depths 0–3 m (zeros included)."""
    from hpinn.physics.soil import mckyes_total

    material = load_material("ore")
    g = torch.Generator().manual_seed(9)
    depth = (torch.rand(200, dtype=F64, generator=g) * 3).requires_grad_(True)
    speed = (torch.rand(200, dtype=F64, generator=g) * 2).requires_grad_(True)
    with torch.no_grad():
        depth[:10] = 0.0
    total = mckyes_total(depth, speed, material, WIDTH)
    reference = mckyes_resistance(depth, speed, material, WIDTH).total
    torch.testing.assert_close(total, reference, rtol=1e-12, atol=1e-9)
    assert bool((total[:10] == 0).all()) and bool((total[10:] > 0).all())
    grads = torch.autograd.grad(total.sum(), [depth, speed])
    expected = torch.autograd.grad(reference.sum(), [depth, speed])
    for got, want in zip(grads, expected, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-6)


@pytest.mark.parametrize("name", ["ore", "ore-1to7", "steep"])
@pytest.mark.parametrize(("dtype", "rtol"), [(torch.float64, 1e-12), (torch.float32, 2e-6)])
@pytest.mark.parametrize("speeds", [1, 40])
def test_total_of_a_small_input_without_gradient_runs_in_numpy_with_the_same_values(
    name: str, dtype: torch.dtype, rtol: float, speeds: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """mckyes_total's NumPy twin (no gradient, ≤ NUMPY_MAX_ELEMENTS on the CPU) gives the torch
    path's F_t to float rounding: a (3, 40) batch of depths −0.5–3 m (negative: no force) with
    a broadcast (3, 1) speed or a (3, 40) one (the models' case), each material's wedge table;
    the twin is the one taken."""
    from hpinn.physics import _tensor, soil

    material = load_material("ore" if name == "steep" else name)
    if name == "steep":  # another wedge table: a steeper cutting angle, more friction
        material = replace(material, cutting_angle=1.2, internal_friction=0.8, cohesion=2e4)
    g = torch.Generator().manual_seed(4)
    depth = (torch.rand(3, 40, dtype=F64, generator=g) * 3.5 - 0.5).to(dtype)
    speed = (torch.rand(3, speeds, dtype=F64, generator=g) * 2).to(dtype)
    taken: list[bool] = []
    original = soil._mckyes_total_numpy

    def spy(*args: object, **kwargs: object) -> torch.Tensor:
        taken.append(True)
        return original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(soil, "_mckyes_total_numpy", spy)
    with torch.inference_mode():
        twin = soil.mckyes_total(depth, speed, material, WIDTH)
    assert taken == [True]
    monkeypatch.setattr(_tensor, "NUMPY_MAX_ELEMENTS", 0)
    with torch.inference_mode():
        reference = soil.mckyes_total(depth, speed, material, WIDTH)
    assert taken == [True]  # the reference took the torch path
    assert twin.dtype == dtype and twin.shape == (3, 40)
    scale = float(reference.abs().max())
    torch.testing.assert_close(twin, reference, rtol=rtol, atol=rtol * scale)
    assert bool((twin[depth <= 0] == 0).all()) and bool((twin[depth > 0] > 0).all())
