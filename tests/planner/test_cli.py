"""`hpinn plan` end to end through typer's CliRunner."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from hpinn.cli import plan as plan_cli


@pytest.fixture(scope="module")
def app() -> typer.Typer:
    application = typer.Typer()

    @application.callback()
    def main() -> None:
        """Test harness."""

    plan_cli.register(application)
    return application


def _write(tmp_path: Path) -> tuple[Path, Path]:
    pile = tmp_path / "pile.csv"
    pile.write_text("x,y\n0,-11.6\n5.5,-11.6\n11.5,-7.1\n30,-7.1\n")
    rows = ["cycle_id,t,tip_x,tip_y"]
    s = np.linspace(0.0, 1.0, 41)
    for k in range(3):
        x = 5.5 + 6.5 * s
        y = -11.6 + 4.6 * s**1.5 - (0.4 + 0.4 * k) * np.sin(np.pi * s)
        rows += [f"cut{k},{0.25 * i:.2f},{x[i]:.6f},{y[i]:.6f}" for i in range(41)]
    cands = tmp_path / "cands.csv"
    cands.write_text("\n".join(rows) + "\n")
    return pile, cands


def test_plan_prints_the_ranked_table_and_plots(app: typer.Typer, tmp_path: Path) -> None:
    pile, cands = _write(tmp_path)
    png = tmp_path / "best.png"
    result = CliRunner().invoke(
        app, ["plan", "--pile", str(pile), "--candidates", str(cands), "--plot", str(png)]
    )
    assert result.exit_code == 0, result.output
    ranked = re.findall(r"^\| (\d+) \| (cut\d) \|", result.output, flags=re.M)
    assert sorted(cid for _, cid in ranked) == ["cut0", "cut1", "cut2"]
    assert [int(k) for k, _ in ranked] == [1, 2, 3]
    assert "3 candidates" in result.output
    assert png.stat().st_size > 1000


def test_plan_names_a_bad_pile(app: typer.Typer, tmp_path: Path) -> None:
    pile, cands = _write(tmp_path)
    pile.write_text("x,y\n0,-11.6\n5.5,-11.6\n5.0,-7.1\n")
    result = CliRunner().invoke(app, ["plan", "--pile", str(pile), "--candidates", str(cands)])
    assert result.exit_code != 0
    assert "pile.x[2]" in result.output
