"""The second trajectory family (crowd-first minimum jerk) and the lip-bearing F_n law."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hpinn.data import Dataset, load_dataset
from hpinn.physics import loading
from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from hpinn.physics.dynamics import ShovelMasses, motor_forces_from_motion
from hpinn.physics.kinematics import tip_position, tip_velocity
from hpinn.physics.soil import mckyes_resistance
from hpinn.simulate import (
    SimulationConfig,
    SimulationResult,
    _hidden,
    block_generator,
    simulate,
    simulate_block,
)
from hpinn.simulate.families import (
    CrowdFirstConfig,
    fit_minimum_jerk,
    lip_bearing_normal_resistance,
    other_family_config,
)
from hpinn.simulate.scene import reach

SEED = 5


@pytest.fixture(scope="module")
def family(wk55: ShovelConfig, ore: MaterialConfig) -> SimulationResult:
    """30 clean WK-55 cycles of the second family."""
    torch.set_num_threads(1)
    return simulate(other_family_config(wk55, ore, n_cycles=30, noise=0.0, seed=SEED))


def _cycles(data: Dataset, name: str) -> list[torch.Tensor]:
    lengths = data.cycle_lengths()
    values = torch.from_numpy(data.column(name).copy())
    return list(torch.split(values, lengths.tolist()))


def _random_path(n: int = 4) -> tuple[object, torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(1)
    points = torch.cumsum(1.0 + torch.rand((n, 4, 2), generator=gen, dtype=torch.float64), 1)
    inner = torch.sort(0.15 + 0.7 * torch.rand((n, 2), generator=gen, dtype=torch.float64))[0]
    knots = torch.cat(
        [torch.zeros(n, 1, dtype=torch.float64), inner, torch.ones(n, 1, dtype=torch.float64)], 1
    )
    durations = 10.0 + 6.0 * torch.rand(n, generator=gen, dtype=torch.float64)
    v_end = torch.rand((n, 2), generator=gen, dtype=torch.float64)
    path = fit_minimum_jerk(points, knots, durations, torch.zeros(n, 2, dtype=torch.float64), v_end)
    return path, points, knots * durations.unsqueeze(-1), v_end


def _derivative(path: object, t: torch.Tensor, order: int) -> torch.Tensor:
    s = t.clone().requires_grad_(True)
    out = path.position(s)  # type: ignore[attr-defined]
    axes = []
    for axis in range(2):
        g = out[..., axis]
        for _ in range(order):
            (g,) = torch.autograd.grad(g.sum(), s, create_graph=True)
        axes.append(g)
    return torch.stack(axes, -1).detach()


def test_minimum_jerk_path_meets_its_conditions_with_c4_joints() -> None:
    path, points, times, v_end = _random_path()
    n = points.shape[0]
    at = path.position(times)  # type: ignore[attr-defined]
    torch.testing.assert_close(at, points, rtol=0, atol=1e-9)
    ends = times[:, [0, 3]]
    torch.testing.assert_close(
        _derivative(path, ends, 1)[:, 0], torch.zeros(n, 2, dtype=torch.float64), rtol=0, atol=1e-9
    )
    torch.testing.assert_close(_derivative(path, ends, 1)[:, 1], v_end, rtol=0, atol=1e-9)
    for end in (0, 1):
        assert float(_derivative(path, ends, 2)[:, end].abs().max()) < 1e-9
    # derivatives 1..4 continuous across each via point, the fifth jumps (quintic pieces)
    eps = 1e-7
    for j in (1, 2):
        left, right = times[:, j : j + 1] - eps, times[:, j : j + 1] + eps
        for order in range(1, 5):
            a, b = _derivative(path, left, order), _derivative(path, right, order)
            scale = float(a.abs().max()) + 1.0
            assert float((a - b).abs().max()) < 1e-4 * scale, order
    # held at the end point after the cycle
    after = path.position(times[:, 3:] + 1.0)  # type: ignore[attr-defined]
    torch.testing.assert_close(after[:, 0], points[:, 3], rtol=0, atol=1e-9)


def test_minimum_jerk_path_has_the_least_jerk() -> None:
    """Any admissible perturbation (zero at the via points, same end conditions) adds jerk."""
    path, _, times, _ = _random_path(n=2)
    t = torch.stack(
        [torch.linspace(0.0, float(times[i, 3]), 4001, dtype=torch.float64) for i in range(2)]
    )
    tau = t / times[:, 3:]
    knots = times / times[:, 3:]
    bump = tau**3 * (1 - tau) ** 3 * (tau - knots[:, 1:2]) * (tau - knots[:, 2:3])

    def jerk_integral(extra: torch.Tensor) -> torch.Tensor:
        s = t.clone().requires_grad_(True)
        p = path.position(s)[..., 0]  # type: ignore[attr-defined]
        bump_s = (
            (s / times[:, 3:]) ** 3
            * (1 - s / times[:, 3:]) ** 3
            * (s / times[:, 3:] - knots[:, 1:2])
            * (s / times[:, 3:] - knots[:, 2:3])
        )
        g = p + extra * bump_s
        for _ in range(3):
            (g,) = torch.autograd.grad(g.sum(), s, create_graph=True)
        return torch.trapezoid(g.detach() ** 2, t, dim=1)

    base = jerk_integral(torch.zeros(2, 1, dtype=torch.float64))
    assert bump.abs().max() > 0
    for eps in (0.5, -0.5, 5.0):
        assert bool((jerk_integral(torch.full((2, 1), eps, dtype=torch.float64)) > base).all())


def test_second_family_cycles_are_feasible_and_smooth(
    family: SimulationResult, wk55: ShovelConfig
) -> None:
    data = family.dataset
    lengths = data.cycle_lengths()
    config = other_family_config(wk55, load_material("ore"))
    assert config.duration == pytest.approx(16.0)
    # variable durations, 75–100 % of the longest cycle
    assert lengths.max() <= config.n_samples and lengths.min() >= 0.75 * (config.n_samples - 1)
    assert len(set(lengths.tolist())) > 5
    peaks, limits = family.report.peak_values(), family.report.limit_values()
    for name, limit in limits.items():
        if limit is not None:
            assert peaks[name] <= limit, name
    dt = float(data.meta.dt or 0.0)
    for psi, r, psi_d, r_d, psi_dd, r_dd, depth in zip(
        *(
            _cycles(data, c)
            for c in ("psi", "r", "psi_dot", "r_dot", "psi_ddot", "r_ddot", "depth")
        ),
        strict=True,
    ):
        # exact derivatives: the central differences agree to O(Δt²) everywhere (a kink or a
        # jump in the velocity or acceleration would break this)
        for x, xd, xdd in ((psi, psi_d, psi_dd), (r, r_d, r_dd)):
            fd = (x[2:] - x[:-2]) / (2 * dt)
            assert float((fd - xd[1:-1]).abs().max()) < 5e-3 * float(xd.abs().max())
            fdd = (xd[2:] - xd[:-2]) / (2 * dt)
            assert float((fdd - xdd[1:-1]).abs().max()) < 5e-2 * float(xdd.abs().max())
        assert float(psi_d[0].abs()) < 1e-12 and float(r_d[0].abs()) < 1e-12  # at rest at B
        assert float(depth.max()) > 0.3 and float(depth[-1]) < 1e-9  # digs, ends out of the pile
        x = tip_position(psi, r, wk55.dipper_length)[..., 0]
        assert float(torch.diff(x).min()) > -0.01  # never backs out of the bank


def test_second_family_is_not_the_default_shape(
    family: SimulationResult, wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """Crowd-first: the handle extends early; the sextic family's extension is later."""
    default = simulate(SimulationConfig(shovel=wk55, material=ore, n_cycles=30, seed=SEED))

    def crowd_share_at_third(data: Dataset) -> float:
        shares = []
        for r in _cycles(data, "r"):
            k = len(r) // 3
            travel = float(r.max() - r[0])
            shares.append(float(r[k] - r[0]) / travel)
        return float(np.median(shares))

    assert crowd_share_at_third(family.dataset) > crowd_share_at_third(default.dataset) + 0.15


def test_recorded_motor_forces_satisfy_the_equations_of_motion(
    family: SimulationResult, wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """F_t, m_t and the motor forces recomputed from the file's columns, cycle by cycle."""
    data = family.dataset
    dt = float(data.meta.dt or 0.0)
    names = (
        "psi",
        "r",
        "psi_dot",
        "r_dot",
        "psi_ddot",
        "r_ddot",
        "depth",
        "tangential_resistance",
        "normal_resistance",
        "loaded_mass",
        "hoist_force_clean",
        "crowd_force_clean",
    )
    for psi, r, psi_d, r_d, psi_dd, r_dd, depth, f_t, f_n, m_t, hoist, crowd in zip(
        *(_cycles(data, c) for c in names), strict=True
    ):
        q = torch.stack([psi, r], -1)[None]
        qd = torch.stack([psi_d, r_d], -1)[None]
        qdd = torch.stack([psi_dd, r_dd], -1)[None]
        v = tip_velocity(psi, r, psi_d, r_d, wk55.dipper_length)
        speed = torch.linalg.vector_norm(v, dim=-1)[None]
        mck = mckyes_resistance(depth[None], speed, ore, wk55.dipper_width, gravity=wk55.gravity)
        torch.testing.assert_close(mck.total, f_t[None], rtol=1e-9, atol=1e-6)
        load = loading.loaded_mass(
            depth[None],
            speed,
            dt,
            width=wk55.dipper_width,
            density=ore.density,
            capacity=wk55.dipper_capacity,
        )
        torch.testing.assert_close(load.mass, m_t[None], rtol=1e-9, atol=1e-6)
        law = lip_bearing_normal_resistance(
            depth[None],
            speed,
            load.mass,
            material=ore,
            density=ore.density,
            capacity=wk55.dipper_capacity,
            dipper_width=wk55.dipper_width,
            dipper_length=wk55.dipper_length,
            gravity=wk55.gravity,
        )
        torch.testing.assert_close(law, f_n[None], rtol=1e-12, atol=1e-9)
        forces = motor_forces_from_motion(
            q,
            qd,
            qdd,
            ShovelMasses.from_config(wk55, loaded_mass=load.mass),
            (wk55.sheave_x, wk55.sheave_y),
            f_t[None],
            f_n[None],
            load.rate,
        )
        torch.testing.assert_close(forces.hoist, hoist[None], rtol=1e-9, atol=1e-3)
        torch.testing.assert_close(forces.crowd, crowd[None], rtol=1e-9, atol=1e-3)


def test_lip_bearing_law_differs_from_the_default_and_from_k_ft(
    family: SimulationResult, wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    data = family.dataset
    f_t, f_n, depth = (
        data.column(c) for c in ("tangential_resistance", "normal_resistance", "depth")
    )
    assert np.all(f_n[depth == 0.0] == 0.0) and f_n.min() >= 0.0
    k = float(f_n @ f_t / (f_t @ f_t))
    assert np.linalg.norm(f_n - k * f_t) / np.linalg.norm(f_n) > 0.25
    inside = f_t > 0.05 * f_t.max()
    ratio = f_n[inside] / f_t[inside]
    assert np.quantile(ratio, 0.95) / np.quantile(ratio, 0.05) > 3.0
    # the default law on the same cycles is another force
    default = _hidden.normal_resistance(
        torch.from_numpy(f_t.copy())[None],
        torch.from_numpy(depth.copy())[None],
        torch.from_numpy(data.column("loaded_mass").copy())[None],
        dt=0.1,
        density=ore.density,
        capacity=wk55.dipper_capacity,
        dipper_width=wk55.dipper_width,
        dipper_length=wk55.dipper_length,
        gravity=wk55.gravity,
    )[0].numpy()  # one long row: the compaction state runs over the cycle boundaries
    assert np.linalg.norm(f_n - default) / np.linalg.norm(default) > 0.2


def test_lip_bearing_law_is_the_documented_formula_and_froude_consistent(
    ore: MaterialConfig,
) -> None:
    rng = np.random.default_rng(4)
    depth = np.clip(rng.normal(0.8, 0.9, (3, 40)), 0.0, None)
    speed = rng.uniform(0.0, 1.2, (3, 40))
    mass = np.cumsum(rng.uniform(0.0, 2000.0, (3, 40)), axis=1)
    gamma, cap, width, l_d, g = ore.density, 20.0, 4.34, 3.22, 9.81
    fill = np.clip(mass / (gamma * cap), 0.0, 1.0)
    expected = (
        (1.0 / math.tan(ore.cutting_angle))
        * (1.0 + 4.0 * fill)
        * width
        * depth
        * (1.0 * ore.cohesion + 0.5 * gamma * g * depth)
        / (1.0 + speed**2 / (g * l_d) / 0.02)
    )
    assert mass.max() > gamma * cap  # the fill clamp is exercised

    def law(
        d: np.ndarray, v: np.ndarray, m: np.ndarray, material: MaterialConfig, lam: float = 1.0
    ) -> np.ndarray:
        return lip_bearing_normal_resistance(
            torch.from_numpy(d),
            torch.from_numpy(v),
            torch.from_numpy(m),
            material=material,
            density=gamma,
            capacity=cap * lam**3,
            dipper_width=width * lam,
            dipper_length=l_d * lam,
            gravity=g,
        ).numpy()

    np.testing.assert_allclose(law(depth, speed, mass, ore), expected, rtol=1e-12)
    lam = 7.0
    scaled = load_material("ore")
    import dataclasses

    scaled = dataclasses.replace(scaled, cohesion=ore.cohesion * lam)
    np.testing.assert_allclose(
        law(depth * lam, speed * math.sqrt(lam), mass * lam**3, scaled, lam),
        expected * lam**3,
        rtol=1e-12,
    )
    # slower and flatter-cut digging bears harder on the lip
    slow = law(depth, speed * 0.5, mass, ore)
    assert np.all(slow[depth > 0] > expected[depth > 0])
    steep = dataclasses.replace(ore, cutting_angle=ore.cutting_angle + 0.2)
    assert np.all(law(depth, speed, mass, steep)[depth > 0] < expected[depth > 0])


def test_metadata_records_the_family_and_the_default_files_are_unchanged(
    family: SimulationResult, wk55_clean: SimulationResult
) -> None:
    extra = family.dataset.meta.extra
    assert extra["trajectory_family"] == "crowd-first"
    assert extra["normal_law"] == "lip-bearing"
    assert extra["crowd_first"] == CrowdFirstConfig().to_dict()
    assert extra["hidden_normal_law"] == "hpinn.simulate.families lip-bearing v1"
    default = wk55_clean.dataset.meta.extra
    assert "trajectory_family" not in default and "normal_law" not in default
    assert default["hidden_normal_law"] == "hpinn.simulate._hidden v1"


def test_family_and_law_are_independent_choices(wk55: ShovelConfig, ore: MaterialConfig) -> None:
    """The crowd-first paths with the default law, the sextic paths with the new law."""
    base = SimulationConfig(shovel=wk55, material=ore, n_cycles=1, duration=16.0)
    import dataclasses

    for family, law in (("crowd-first", "fill-compaction"), ("sextic", "lip-bearing")):
        config = dataclasses.replace(base, trajectory_family=family, normal_law=law)
        block = simulate_block(config, block_generator(SEED, 0, 0), n=32)
        assert int(block.feasible.sum()) >= 4
        if family == "sextic":
            assert bool((block.samples == config.n_samples).all())
        else:
            assert int(block.samples.min()) < config.n_samples
    with pytest.raises(ValueError, match=r"trajectory_family.*sextic, crowd-first"):
        dataclasses.replace(base, trajectory_family="spline")
    with pytest.raises(ValueError, match=r"normal_law.*fill-compaction, lip-bearing"):
        dataclasses.replace(base, normal_law="k-ft")
    with pytest.raises(ValueError, match="duration_share"):
        CrowdFirstConfig(duration_share=(0.5, 1.2))


def test_the_family_is_froude_scaled_with_the_shovel() -> None:
    """The prototype's family: same dimensionless draws, durations ×1/√7 up to the Δt grid."""
    wk55, proto = load_shovel("wk55"), load_shovel("prototype")
    assert reach(wk55) / reach(proto) == pytest.approx(7.0, rel=1e-9)
    cfg = other_family_config(proto, load_material("ore-1to7"))
    assert cfg.duration == pytest.approx(6.0)
    assert other_family_config(wk55, load_material("ore"), dt=0.05).duration == pytest.approx(16.0)


def test_cli_selects_the_family(tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from hpinn.cli import simulate as simulate_cli

    app = typer.Typer()

    @app.callback()
    def main() -> None:
        """Test harness."""

    simulate_cli.register(app)
    out = tmp_path / "family.parquet"
    result = CliRunner().invoke(
        app,
        [
            "simulate",
            "--cycles",
            "4",
            "--duration",
            "16",
            "--trajectory-family",
            "crowd-first",
            "--normal-law",
            "lip-bearing",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    data = load_dataset(out)
    assert data.meta.extra["trajectory_family"] == "crowd-first"
    assert data.meta.extra["normal_law"] == "lip-bearing"
    assert len(set(data.cycle_lengths().tolist())) > 1
    bad = CliRunner().invoke(
        app, ["simulate", "--cycles", "2", "--normal-law", "nope", "--out", str(out)]
    )
    assert bad.exit_code != 0 and "normal-law" in bad.output
