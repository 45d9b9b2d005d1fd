"""The perturbation study: the perturbed configurations, and a tiny run end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hpinn.physics.config import load_shovel
from hpinn.study.robustness import (
    PERTURBATIONS,
    TRUE_MATERIAL,
    RobustnessConfig,
    perturb,
    run_robustness,
)


def test_perturbations_change_what_they_name() -> None:
    s = load_shovel("wk55")
    heavy, mat = perturb(s, TRUE_MATERIAL, "masses x1.1")
    assert heavy.handle_mass == pytest.approx(1.1 * s.handle_mass)
    assert heavy.dipper_mass == pytest.approx(1.1 * s.dipper_mass) and mat == TRUE_MATERIAL
    moved, _ = perturb(s, TRUE_MATERIAL, "sheave -0.3 m")
    assert moved.sheave_x == pytest.approx(s.sheave_x - 0.3) and moved.sheave_y == s.sheave_y
    both, swapped = perturb(s, TRUE_MATERIAL, "combined")
    assert swapped.name == "ore" and both.sheave_x == pytest.approx(s.sheave_x + 0.3)
    assert perturb(s, TRUE_MATERIAL, "exact") == (s, TRUE_MATERIAL)
    with pytest.raises(ValueError, match="unknown perturbation"):
        RobustnessConfig(perturbations=("masses x2",))
    assert set(PERTURBATIONS) >= {"exact", "material: ore", "combined"}


def test_tiny_study_runs_and_the_wrong_material_shows(tmp_path: Path) -> None:
    cfg = RobustnessConfig(n_cycles=12, noise=0.0, kinds=("analytical",),
                           perturbations=("exact", "material: ore"))  # fmt: skip
    summary = run_robustness(cfg, tmp_path, log=lambda s: None)
    rows = {r["perturbation"]: r for r in summary["rows"]}
    assert set(rows) == {"exact", "material: ore"}
    assert rows["exact"]["F_t_r2"] > 0.99  # McKyes with the true material is the truth's F_t
    assert rows["material: ore"]["F_t_r2"] < rows["exact"]["F_t_r2"] - 0.01
    doc = json.loads((tmp_path / "robustness.json").read_text())
    assert (
        len(doc["rows"]) == 2
        and "| material: ore | analytical |" in (tmp_path / "robustness.md").read_text()
    )


def test_identified_kind_undoes_wrong_masses(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown model kind"):
        RobustnessConfig(kinds=("hpinn+ident",))
    cfg = RobustnessConfig(n_cycles=40, noise=0.0, kinds=("analytical", "analytical+id"),
                           perturbations=("masses x1.1",))  # fmt: skip
    rows = {r["kind"]: r for r in run_robustness(cfg, tmp_path, log=lambda s: None)["rows"]}
    assert rows["analytical"]["identified"] is None
    found = rows["analytical+id"]["identified"]
    truth = load_shovel("wk55")
    assert found["handle_mass"] == pytest.approx(truth.handle_mass, rel=0.01)
    assert found["dipper_mass"] == pytest.approx(truth.dipper_mass, rel=0.01)
    assert (
        rows["analytical"]["hoist_r2_clean"]
        < 0.95
        < 0.999
        < rows["analytical+id"]["hoist_r2_clean"]
    )
    assert rows["analytical+id"]["F_n_r2"] > 0.5 > rows["analytical"]["F_n_r2"]
    assert "| masses x1.1 | analytical+id |" in (tmp_path / "robustness.md").read_text()


def test_material_identified_kind_undoes_the_wrong_material(tmp_path: Path) -> None:
    cfg = RobustnessConfig(n_cycles=20, noise=0.0, kinds=("analytical", "analytical+idm"),
                           perturbations=("material: ore",))  # fmt: skip
    rows = {r["kind"]: r for r in run_robustness(cfg, tmp_path, log=lambda s: None)["rows"]}
    found = rows["analytical+idm"]["identified"]
    assert found["density"] == pytest.approx(TRUE_MATERIAL.density, rel=0.01)
    assert found["cohesion"] == pytest.approx(TRUE_MATERIAL.cohesion, rel=0.05)
    assert found["internal_friction"] == pytest.approx(TRUE_MATERIAL.internal_friction, abs=0.01)
    # F_t of the identified material is the truth's; the believed ore's is not
    assert rows["analytical"]["F_t_r2"] < 0.99 < 0.999 < rows["analytical+idm"]["F_t_r2"]
    assert "| material: ore | analytical+idm |" in (tmp_path / "robustness.md").read_text()
    assert "kg/m³, c " in (tmp_path / "robustness.md").read_text()


def test_the_second_family_is_the_studys_data_when_asked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown family"):
        RobustnessConfig(family="sextic")
    rows = {}
    for family in ("default", "crowd-first"):
        cfg = RobustnessConfig(n_cycles=12, noise=0.0, kinds=("analytical",),
                               perturbations=("exact",), family=family)  # fmt: skip
        rows[family] = run_robustness(cfg, tmp_path / family, log=lambda s: None)["rows"][0]
    assert "crowd-first family" in (tmp_path / "crowd-first" / "robustness.md").read_text()
    # the lip-bearing F_n law is not proportional to F_t: the analytical F_n = k F_t misses it
    assert rows["crowd-first"]["F_n_r2"] < rows["default"]["F_n_r2"] - 0.05
    assert rows["crowd-first"]["F_t_r2"] > 0.99  # McKyes with the true material, either family
