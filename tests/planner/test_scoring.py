"""Scoring and ranking of candidate trajectories (hpinn.planner.scoring)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from hpinn.inference import Predictor, WindowInput
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.physics.kinematics import bail_point, tip_position
from hpinn.planner import (
    Candidate,
    CandidateError,
    CandidateScore,
    ProfileSurface,
    rank,
    score_candidates,
)
from hpinn.planner.scoring import ScoreResult
from hpinn.planner.surface import Surface
from hpinn.simulate import PileSurface, SimulationConfig, block_generator, simulate_block
from tests.planner.conftest import bank


def joint_candidates(n: int = 4, steps: int = 61, dt: float = 0.2) -> list[Candidate]:
    """Cuts from the toe of :func:`bank` up through the face, of different depths."""
    s = np.linspace(0.0, 1.0, steps)
    out = []
    for k in range(n):
        x = 5.5 + 6.5 * s
        y = -11.6 + 4.6 * s**1.5 - (0.4 + 0.3 * k) * np.sin(np.pi * s)
        p = np.hypot(x, y)
        out.append(Candidate(id=f"c{k}", dt=dt, psi=np.arctan2(x, -y), r=p - 3.22))
    return out


def score(
    predictor: Predictor,
    shovel: ShovelConfig,
    material: MaterialConfig,
    candidates: list[Candidate],
    surface: Surface | None = None,
) -> ScoreResult:
    return score_candidates(
        predictor.predict, candidates, surface or bank(), shovel=shovel, material=material
    )


def test_depth_is_max_zero_surface_minus_tip(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    cands = joint_candidates()
    surface = bank()
    result = score(predictor, shovel, material, cands, surface)
    for c, s in zip(cands, result.candidates, strict=True):
        tip = tip_position(torch.tensor(c.psi), torch.tensor(c.r), shovel.dipper_length)
        ys = surface.height_at(tip[:, 0])
        expected = np.maximum(0.0, (ys - tip[:, 1]).numpy())
        assert np.allclose(s.array("depth"), expected, rtol=0, atol=1e-12)
        assert s.array("depth").max() > 0.3


def test_forces_are_the_predictors_on_the_same_windows(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    cands = joint_candidates()
    result = score(predictor, shovel, material, cands)
    windows = [
        WindowInput(psi=s.array("psi"), r=s.array("r"), depth=s.array("depth"), dt=c.dt)
        for c, s in zip(cands, result.candidates, strict=True)
    ]
    direct = predictor.predict(windows)
    for d, s in zip(direct, result.candidates, strict=True):
        assert np.array_equal(d.hoist_force, s.array("hoist_force"))
        assert np.array_equal(d.crowd_force, s.array("crowd_force"))
        assert d.loaded_mass is not None
        assert s.payload == float(d.loaded_mass[-1])


def test_energy_is_the_integral_of_positive_motor_power(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    cands = joint_candidates(2)
    result = score(predictor, shovel, material, cands)
    for c, s in zip(cands, result.candidates, strict=True):
        psi, r = torch.tensor(c.psi), torch.tensor(c.r)
        ell = torch.linalg.vector_norm(
            torch.tensor([shovel.sheave_x, shovel.sheave_y], dtype=torch.float64)
            - bail_point(psi, r),
            dim=-1,
        ).numpy()
        ell_dot = np.gradient(ell, c.dt)
        r_dot = np.gradient(np.asarray(c.r), c.dt)
        power = s.array("hoist_force") * -ell_dot + s.array("crowd_force") * r_dot
        energy = np.trapezoid(np.maximum(power, 0.0), dx=c.dt)
        assert s.energy == pytest.approx(energy, rel=0.02)
        assert s.net_energy == pytest.approx(np.trapezoid(power, dx=c.dt), rel=0.05)
        assert np.allclose(
            s.array("hoist_power"), s.array("hoist_force") * -ell_dot, rtol=0.05, atol=2e4
        )
        assert s.energy_per_tonne == pytest.approx(s.energy / (s.payload / 1000.0))
        assert s.fill == pytest.approx(s.payload / (material.density * shovel.dipper_capacity))
        assert s.duration == pytest.approx((len(s.array("depth")) - 1) * c.dt)
        assert s.peak_hoist_force == pytest.approx(np.abs(s.array("hoist_force")).max())


def test_tip_space_candidate_equals_its_joint_space_source(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    cands = joint_candidates(3)
    tips = []
    for c in cands:
        p = tip_position(torch.tensor(c.psi), torch.tensor(c.r), shovel.dipper_length).numpy()
        tips.append(Candidate(id=c.id, dt=c.dt, tip_x=p[:, 0], tip_y=p[:, 1]))
    a = score(predictor, shovel, material, cands)
    b = score(predictor, shovel, material, tips)
    assert a.ranking == b.ranking
    for x, y in zip(a.candidates, b.candidates, strict=True):
        assert x.feasible == y.feasible
        assert [v.kind for v in x.violations] == [v.kind for v in y.violations]
        for name in ("energy", "net_energy", "payload", "peak_hoist_force", "peak_crowd_force"):
            assert getattr(x, name) == pytest.approx(getattr(y, name), rel=1e-4)
        assert np.allclose(x.array("depth"), y.array("depth"), atol=1e-9)


class _OnePile:
    """The simulator's own pile surface of cycle ``i`` as a planner surface."""

    def __init__(self, pile: PileSurface, i: int) -> None:
        self.pile = dataclasses.replace(
            pile,
            toe_x=pile.toe_x[i : i + 1],
            slope=pile.slope[i : i + 1],
            height=pile.height[i : i + 1],
            amplitude=pile.amplitude[i : i + 1],
            wavenumber=pile.wavenumber[i : i + 1],
            phase=pile.phase[i : i + 1],
        )

    def height_at(self, x: torch.Tensor) -> torch.Tensor:
        return self.pile.height_at(x.reshape(1, -1)).reshape(x.shape)


def test_simulated_cycles_on_the_simulators_pile_give_the_datasets_depth(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    config = SimulationConfig(shovel=shovel, material=material, n_cycles=1)
    block = simulate_block(config, block_generator(3, 0, 0), n=4)
    for i in range(4):
        cand = Candidate(id=str(i), dt=config.dt, psi=block.psi[i].numpy(), r=block.r[i].numpy())
        result = score(predictor, shovel, material, [cand], _OnePile(block.pile, i))
        assert np.allclose(
            result.candidates[0].array("depth"), block.depth[i].numpy(), rtol=0, atol=1e-9
        )
        assert block.depth[i].max() > 0


def test_violations_name_the_limit_and_first_step(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    cands = joint_candidates(1)
    base = score(predictor, shovel, material, cands).candidates[0]
    hoist = base.array("hoist_force")
    limit = float(np.median(np.abs(hoist)))
    tight = dataclasses.replace(shovel, hoist_force_max=limit, crowd_speed_max=None)
    s = score(predictor, tight, material, cands).candidates[0]
    found = {v.kind: v for v in s.violations}
    assert not s.feasible
    assert found["hoist_force"].first_step == int(np.flatnonzero(np.abs(hoist) > limit)[0])
    assert found["hoist_force"].value == pytest.approx(np.abs(hoist).max())
    assert found["hoist_force"].limit == limit
    assert "crowd_speed" not in found  # a limit the configuration leaves out is not checked
    low = score(predictor, shovel, material, cands, ProfileSurface.from_points([0, 1], [-30, -30]))
    kinds = [v.kind for v in low.candidates[0].violations]
    assert "never_enters_pile" in kinds


def _score(i: int, feasible: bool, e: float | None) -> CandidateScore:
    return CandidateScore(
        id=str(i),
        feasible=feasible,
        violations=(),
        payload=1.0,
        fill=0.0,
        energy=1.0,
        net_energy=1.0,
        energy_per_tonne=e,
        peak_hoist_force=float(10 - i),
        peak_crowd_force=0.0,
        duration=float(i),
        series={},
    )


def test_ranking_puts_feasible_first_by_the_objective() -> None:
    scores = [
        _score(0, False, 1.0),
        _score(1, True, 5.0),
        _score(2, True, None),
        _score(3, True, 2.0),
        _score(4, False, 0.5),
    ]
    assert rank(scores, "energy_per_tonne") == ["3", "1", "2", "4", "0"]
    assert rank(scores, "duration") == ["1", "2", "3", "0", "4"]
    assert rank(scores, "peak_hoist_force") == ["3", "2", "1", "4", "0"]
    with pytest.raises(ValueError, match="unknown objective"):
        rank(scores, "speed")


@pytest.mark.parametrize(
    ("change", "field", "step"),
    [
        ({"psi": [0.1, math.nan, 0.3, 0.4]}, "psi", 1),
        ({"r": [9.0, 9.1, 9.2]}, "r", None),
        ({"dt": 0.0}, "dt", None),
        ({"psi": [0.1, 0.2], "r": [9.0, 9.1]}, "psi", None),
        ({"tip_x": [1.0, 2.0, 3.0, 4.0]}, "psi", None),
        ({"r": [9.0, -1.0, 9.2, 9.3]}, "r", 1),
    ],
)
def test_bad_candidates_name_index_id_field_and_step(
    predictor: Predictor,
    shovel: ShovelConfig,
    material: MaterialConfig,
    change: dict[str, object],
    field: str,
    step: int | None,
) -> None:
    good = Candidate(id="ok", dt=0.1, psi=[0.1, 0.2, 0.3, 0.4], r=[9.0, 9.1, 9.2, 9.3])
    bad = dataclasses.replace(good, id="bad", **change)  # type: ignore[arg-type]
    with pytest.raises(CandidateError) as err:
        score(predictor, shovel, material, [good, bad])
    assert (err.value.index, err.value.candidate_id) == (1, "bad")
    assert (err.value.field, err.value.step) == (field, step)


def test_a_tip_out_of_reach_is_refused_naming_the_step(
    predictor: Predictor, shovel: ShovelConfig, material: MaterialConfig
) -> None:
    x = [6.0, 8.0, 40.0, 9.0]
    cand = Candidate(id="far", dt=0.1, tip_x=x, tip_y=[-11.0, -10.0, -9.0, -8.0])
    with pytest.raises(CandidateError, match="out of reach") as err:
        score(predictor, shovel, material, [cand])
    assert (err.value.field, err.value.step, err.value.candidate_id) == ("tip_x", 2, "far")
