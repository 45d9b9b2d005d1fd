"""Determinism, noise, the hidden law, trajectories, scenes, configs and isolation."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hpinn.data import write_dataset
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.simulate import (
    GENERATOR_VERSION,
    NOISY_COLUMNS,
    CycleBlock,
    SceneConfig,
    SimulationConfig,
    SimulationResult,
    _hidden,
    fit_sextic,
    simulate,
)
from hpinn.simulate.scene import draw_piles, reach
from tests.simulate.conftest import N_CYCLES, SEED

LATENT_AND_CLEAN = (
    "t",
    "depth",
    "tangential_resistance",
    "normal_resistance",
    "loaded_mass",
    "hoist_force_clean",
    "crowd_force_clean",
)


def test_same_seed_gives_the_same_file_bytes(
    tmp_path: Path, wk55: ShovelConfig, ore: MaterialConfig, wk55_noisy: SimulationResult
) -> None:
    again = simulate(
        SimulationConfig(shovel=wk55, material=ore, n_cycles=N_CYCLES, seed=SEED, noise=0.10)
    )
    for suffix in (".parquet", ".csv"):
        a = write_dataset(wk55_noisy.dataset, tmp_path / f"a{suffix}").read_bytes()
        b = write_dataset(again.dataset, tmp_path / f"b{suffix}").read_bytes()
        assert a == b
    assert again.dataset.fingerprint == wk55_noisy.dataset.fingerprint


def test_smaller_run_is_a_prefix_and_other_seeds_differ(
    wk55: ShovelConfig, ore: MaterialConfig, wk55_clean: SimulationResult
) -> None:
    small = simulate(SimulationConfig(shovel=wk55, material=ore, n_cycles=7, seed=SEED)).dataset
    full = wk55_clean.dataset
    rows = int(small.cycle_lengths().sum())
    for name in small.columns:
        np.testing.assert_array_equal(small.column(name), full.column(name)[:rows], err_msg=name)
    other = simulate(SimulationConfig(shovel=wk55, material=ore, n_cycles=7, seed=SEED + 1))
    assert not np.array_equal(other.dataset.column("psi"), small.column("psi"))


def test_noise_statistics(wk55_clean: SimulationResult, wk55_noisy: SimulationResult) -> None:
    """x(1 + ε), ε ~ U(−a, a) per sample on the noisy channels; everything else stays clean."""
    a = 0.10
    clean, noisy = wk55_clean.dataset, wk55_noisy.dataset
    for name in NOISY_COLUMNS:
        x, y = clean.column(name), noisy.column(name)
        keep = np.abs(x) > 1e-12
        eps = y[keep] / x[keep] - 1.0
        n = eps.size
        assert eps.min() >= -a - 1e-12 and eps.max() <= a + 1e-12, name
        assert eps.min() < -0.95 * a and eps.max() > 0.95 * a, name
        sigma = a / math.sqrt(3.0)
        assert abs(eps.mean()) < 5.0 * sigma / math.sqrt(n), name
        assert abs(eps.std() / sigma - 1.0) < 0.05, name
    # channels are perturbed independently
    e1 = noisy.column("psi") / clean.column("psi") - 1.0
    e2 = noisy.column("r") / clean.column("r") - 1.0
    assert abs(np.corrcoef(e1, e2)[0, 1]) < 0.05
    for name in LATENT_AND_CLEAN:
        np.testing.assert_array_equal(noisy.column(name), clean.column(name), err_msg=name)
    np.testing.assert_array_equal(noisy.column("hoist_force_clean"), clean.column("hoist_force"))
    assert noisy.meta.noise == a and clean.meta.noise == 0.0


def test_hidden_law_is_not_a_constant_multiple_of_ft(wk55_clean: SimulationResult) -> None:
    data = wk55_clean.dataset
    f_t = data.column("tangential_resistance")
    f_n = data.column("normal_resistance")
    depth = data.column("depth")
    assert np.all(f_n[depth == 0.0] == 0.0)
    assert f_n.min() >= 0.0
    inside = f_t > 0.05 * f_t.max()
    ratio = f_n[inside] / f_t[inside]
    assert ratio.min() > 0.15 and ratio.max() < 1.5
    assert np.quantile(ratio, 0.95) - np.quantile(ratio, 0.05) > 0.3
    # the best constant k leaves a large residual
    k = float(f_n @ f_t / (f_t @ f_t))
    assert np.linalg.norm(f_n - k * f_t) / np.linalg.norm(f_n) > 0.15
    # the ratio varies within cycles and between cycles
    lengths = data.cycle_lengths()
    spreads, means = [], []
    for start, n in zip(np.cumsum(lengths) - lengths, lengths, strict=True):
        sl = slice(int(start), int(start + n))
        m = f_t[sl] > 0.05 * f_t.max()
        r = f_n[sl][m] / f_t[sl][m]
        spreads.append(r.max() - r.min())
        means.append(r.mean())
    assert np.median(spreads) > 0.2
    assert np.std(means) > 0.03


def test_hidden_law_depends_on_the_digging_history() -> None:
    """Same current sample, different past: different F_n (fill and compaction lag)."""
    t = 30
    f_t = torch.full((2, t), 2e5, dtype=torch.float64)
    depth = torch.zeros((2, t), dtype=torch.float64)
    depth[0, :] = 1.0
    depth[1, -1] = 1.0  # only the last sample in the pile
    mass = torch.zeros((2, t), dtype=torch.float64)
    mass[0] = torch.linspace(0.0, 4e4, t, dtype=torch.float64)
    mass[1, -1] = 4e4  # same current fill
    args = {
        "dt": 0.1,
        "density": 1800.0,
        "capacity": 54.88,
        "dipper_width": 4.34,
        "dipper_length": 3.22,
        "gravity": 9.81,
    }
    f_n = _hidden.normal_resistance(f_t, depth, mass, **args)
    assert float(f_n[0, -1]) > 1.1 * float(f_n[1, -1])
    # and it is zero where the depth (hence F_t) is zero
    f_t_out = torch.where(depth > 0, f_t, torch.zeros_like(f_t))
    out = _hidden.normal_resistance(f_t_out, depth, mass, **args)
    assert torch.all(out[1, :-1] == 0.0)


def test_hidden_law_is_the_documented_formula() -> None:
    """docs/physics.md §8.4, recomputed sample by sample with the documented constants."""
    rng = np.random.default_rng(3)
    steps, dt = 50, 0.07
    depth = np.clip(rng.normal(0.8, 0.9, (3, steps)), 0.0, None)
    f_t = 1e5 * depth * rng.uniform(0.5, 1.5, (3, steps))
    mass = np.cumsum(rng.uniform(0.0, 900.0, (3, steps)), axis=1)
    gamma, cap, width, l_d, g = 1800.0, 8.0, 4.34, 3.22, 9.81
    tau = 4.0 * math.sqrt(l_d / g)
    expected = np.empty_like(depth)
    for b in range(3):
        chi = 0.0
        for k in range(steps):
            fill = min(mass[b, k] / (gamma * cap), 1.0)
            expected[b, k] = f_t[b, k] * (0.2 + 0.6 * fill) + 0.5 * chi * width * gamma * g * (
                l_d * depth[b, k]
            )
            drive = min(depth[b, k] / (0.5 * l_d), 1.0)
            chi += (1.0 - math.exp(-dt / tau)) * (drive - chi)
    assert mass.max() > gamma * cap  # the fill clamp is exercised
    got = _hidden.normal_resistance(
        torch.from_numpy(f_t),
        torch.from_numpy(depth),
        torch.from_numpy(mass),
        dt=dt,
        density=gamma,
        capacity=cap,
        dipper_width=width,
        dipper_length=l_d,
        gravity=g,
    )
    np.testing.assert_allclose(got.numpy(), expected, rtol=1e-12, atol=1e-6)


def test_models_never_import_the_simulator() -> None:
    """At run time: the model side loads no part of hpinn.simulate (hence not the hidden law).

    The static rules (lazy imports included) are the import-linter contracts in pyproject.toml,
    checked by `make lint`."""
    code = (
        "import sys, hpinn.models, hpinn.train, hpinn.inference, hpinn.checkpoint, hpinn.data, "
        "hpinn.physics;"
        "bad = sorted(m for m in sys.modules if m.startswith('hpinn.simulate'));"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_metadata_records_config_split_and_generator(wk55_clean: SimulationResult) -> None:
    meta = wk55_clean.dataset.meta
    assert meta.shovel.name == "wk55" and meta.material.name == "ore"
    assert meta.dt == 0.1 and meta.seed == SEED and meta.noise == 0.0
    assert meta.generator_version == GENERATOR_VERSION
    assert meta.split is not None
    assert (len(meta.split.train), len(meta.split.test)) == (32, 8)
    assert meta.extra["duration"] == 12.0
    assert wk55_clean.dataset.cycle_lengths().tolist() == [121] * N_CYCLES


def test_any_duration_and_dt(wk55: ShovelConfig, ore: MaterialConfig) -> None:
    res = simulate(
        SimulationConfig(shovel=wk55, material=ore, n_cycles=3, duration=17.5, dt=0.25, seed=2)
    )
    assert res.dataset.cycle_lengths().tolist() == [71] * 3
    assert res.dataset.meta.dt == 0.25


def test_trajectory_meets_its_boundary_conditions(wk55_block: CycleBlock) -> None:
    gen = torch.Generator().manual_seed(0)
    n = 5
    start = torch.rand((n, 2), generator=gen, dtype=torch.float64)
    end = start + 3.0
    v_end = torch.rand((n, 2), generator=gen, dtype=torch.float64)
    via = start + 1.0 + torch.rand((n, 2), generator=gen, dtype=torch.float64)
    via_time = torch.full((n,), 0.45, dtype=torch.float64)
    path = fit_sextic(start, end, v_end, via, via_time, duration=12.0)

    def p(t: float) -> torch.Tensor:
        return path.position(torch.full((n, 1), t, dtype=torch.float64))[:, 0]

    def d(t: float, order: int) -> torch.Tensor:
        s = torch.full((n, 1), t, dtype=torch.float64, requires_grad=True)
        out = path.position(s)[:, 0]
        grads = []
        for axis in range(2):
            (g,) = torch.autograd.grad(out[:, axis].sum(), s, create_graph=True)
            if order == 2:
                (g,) = torch.autograd.grad(g.sum(), s, create_graph=True)
            grads.append(g[:, 0])
        return torch.stack(grads, -1).detach()

    torch.testing.assert_close(p(0.0), start)
    torch.testing.assert_close(p(12.0), end)
    torch.testing.assert_close(p(0.45 * 12.0), via)
    torch.testing.assert_close(d(0.0, 1), torch.zeros_like(start))
    torch.testing.assert_close(d(0.0, 2), torch.zeros_like(start))
    torch.testing.assert_close(d(12.0, 1), v_end)
    torch.testing.assert_close(d(12.0, 2), torch.zeros_like(start), atol=1e-10, rtol=0)
    # Eq. 16 form: s(t) = Σ a_k t^k
    t = torch.linspace(0.0, 12.0, 7, dtype=torch.float64)
    coeffs = path.time_coefficients()  # (B, 2, 7)
    powers = t.unsqueeze(-1) ** torch.arange(7, dtype=torch.float64)  # (T, 7)
    eq16 = torch.einsum("bak,tk->bta", coeffs, powers)
    torch.testing.assert_close(eq16, path.position(t.expand(n, -1)))
    # the simulated tips start at rest, as the path's conditions say
    assert float(wk55_block.speed[:, 0].abs().max()) < 1e-12
    assert float(wk55_block.speed[:, 1:].min()) >= 0.0


def test_pile_surface_geometry(wk55: ShovelConfig) -> None:
    flat = SceneConfig(undulation_amplitude=(0.0, 0.0))
    piles = draw_piles(8, flat, wk55, torch.Generator().manual_seed(1))
    toe, crest = piles.toe_x, piles.crest_x
    floor = float(piles.floor_y)
    assert math.isclose(floor, -flat.floor_depth * reach(wk55))
    x = torch.stack([toe - 1.0, toe, 0.5 * (toe + crest), crest + 1.0], dim=1)
    y = piles.height_at(x)
    torch.testing.assert_close(y[:, 0], torch.full_like(toe, floor))
    torch.testing.assert_close(y[:, 1], torch.full_like(toe, floor))
    torch.testing.assert_close(y[:, 2], floor + 0.5 * piles.height)
    torch.testing.assert_close(y[:, 3], floor + piles.height)
    rough = draw_piles(8, SceneConfig(), wk55, torch.Generator().manual_seed(1))
    # the undulations fade in from the toe: the toe and the floor stay where they were
    xr = torch.stack([rough.toe_x - 0.5, rough.toe_x], dim=1)
    torch.testing.assert_close(rough.height_at(xr), torch.full_like(xr, floor))


def test_config_validation(wk55: ShovelConfig, ore: MaterialConfig) -> None:
    with pytest.raises(ValueError, match="whole multiple of dt"):
        SimulationConfig(shovel=wk55, material=ore, duration=12.05, dt=0.1)
    with pytest.raises(ValueError, match="fraction"):
        SimulationConfig(shovel=wk55, material=ore, noise=1.0)
    with pytest.raises(ValueError, match="toe_distance"):
        SceneConfig(toe_distance=(0.4, 0.3))
    scene = SceneConfig(pile_height=(0.2, 0.25))
    assert SceneConfig.from_dict(scene.to_dict()) == scene
    with pytest.raises(ValueError, match="unknown key"):
        SceneConfig.from_dict({"pile_hieght": [0.1, 0.2]})


@pytest.mark.slow
def test_the_papers_dataset_has_1000_cycles_and_an_800_200_split(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    """The paper's dataset at the highest noise level (its time: docs/physics.md, §8.9)."""
    result = simulate(SimulationConfig(shovel=wk55, material=ore, n_cycles=1000, noise=0.25))
    data = result.dataset
    assert data.n_cycles == 1000
    assert data.cycle_lengths().tolist() == [121] * 1000  # 12 s at 0.1 s, both ends
    split = data.meta.split
    assert split is not None and (len(split.train), len(split.test)) == (800, 200)
    assert set(split.train) | set(split.test) == set(data.cycle_ids)
    assert data.meta.extra["resamples"] == result.resamples == result.candidates - 1000


def test_thread_setting_is_restored_and_does_not_change_the_data(
    wk55: ShovelConfig, ore: MaterialConfig
) -> None:
    config = SimulationConfig(shovel=wk55, material=ore, n_cycles=12, seed=5, noise=0.05)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        one = simulate(config)  # threads=1 by default
        assert torch.get_num_threads() == 2
        two = simulate(config, threads=None)  # on torch's 2 threads
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert one.dataset.fingerprint == two.dataset.fingerprint
    with pytest.raises(ValueError, match="threads must be >= 1"):
        simulate(config, threads=0)
