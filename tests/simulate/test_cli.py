"""`hpinn simulate` end to end through typer's CliRunner."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from hpinn.cli import simulate as simulate_cli
from hpinn.data import load_dataset, sidecar_path


@pytest.fixture(scope="module")
def app() -> typer.Typer:
    """A CLI holding only this module's command (isolated from the other commands)."""
    application = typer.Typer()

    @application.callback()
    def main() -> None:
        """Test harness."""

    simulate_cli.register(application)
    return application


def _plain(text: str) -> str:
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def test_simulate_writes_a_valid_parquet_dataset(app: typer.Typer, tmp_path: Path) -> None:
    out = tmp_path / "sub" / "wk55-n10.parquet"
    result = CliRunner().invoke(
        app,
        ["simulate", "--shovel", "wk55", "--cycles", "20", "--noise", "0.10", "--seed", "3",
         "--out", str(out)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    text = _plain(result.output)
    assert "wrote 20 cycles" in text
    assert re.search(r"resampled \d+ infeasible draws of \d+", text)
    assert "hoist_force" in text and "fingerprint" in text
    data = load_dataset(out)
    assert data.n_cycles == 20
    assert data.meta.noise == 0.10 and data.meta.seed == 3
    assert data.meta.shovel.name == "wk55" and data.meta.material.name == "ore"
    assert data.meta.split is not None and len(data.meta.split.test) == 4
    assert data.fingerprint in text.replace("\n", "")


def test_simulate_writes_csv_with_sidecar_and_options(app: typer.Typer, tmp_path: Path) -> None:
    out = tmp_path / "proto.csv"
    result = CliRunner().invoke(
        app,
        ["simulate", "--shovel", "prototype", "--cycles", "5", "--duration", "6",
         "--dt", "0.2", "--test-fraction", "0.4", "--out", str(out)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert sidecar_path(out).is_file()
    data = load_dataset(out)
    assert data.meta.material.name == "ore-1to7"  # the prototype's Froude-scaled material
    assert data.meta.dt == 0.2
    assert data.cycle_lengths().tolist() == [31] * 5
    assert data.meta.split is not None and len(data.meta.split.test) == 2


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--noise", "10"], "not a fraction"),
        (["--noise", "1.0"], "not a fraction"),
        (["--shovel", "wk99"], "not a shipped shovel"),
        (["--material", "cheese"], "not a shipped material"),
        (["--duration", "12.05"], "whole multiple"),
        (["--cycles", "0"], "--cycles"),
    ],
)
def test_simulate_rejects_bad_options(
    app: typer.Typer, tmp_path: Path, args: list[str], fragment: str
) -> None:
    out = tmp_path / "x.parquet"
    result = CliRunner().invoke(app, ["simulate", "--out", str(out), *args])
    assert result.exit_code != 0
    assert fragment in _plain(result.output).replace("\n", " ")
    assert not out.exists()


def test_simulate_rejects_an_unknown_extension(app: typer.Typer, tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["simulate", "--out", str(tmp_path / "x.xlsx")])
    assert result.exit_code != 0
    assert "unsupported extension" in _plain(result.output)


def test_help_documents_every_option(app: typer.Typer) -> None:
    result = CliRunner().invoke(
        app, ["simulate", "--help"], terminal_width=200, env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0
    text = _plain(result.output)
    command = typer.main.get_command(app).commands["simulate"]  # type: ignore[attr-defined]
    options = [p for p in command.params if p.param_type_name == "option" and p.name != "help"]
    assert {o.name for o in options} >= {"out", "shovel", "material", "cycles", "noise", "seed",
                                         "duration", "dt", "test_fraction"}  # fmt: skip
    for option in options:
        assert option.help and len(option.help) > 20, option.name  # every option explained
        for flag in option.opts:
            assert flag in text, flag
    assert "FRACTION" in text and "0.10 means ±10 %" in text


def test_simulate_takes_a_customer_shovel_and_material_file(
    app: typer.Typer, tmp_path: Path
) -> None:
    """Config files instead of shipped names, a 7.5 s cycle at 0.125 s: nothing assumes 12 s."""
    import json

    from hpinn.physics.config import load_material, load_shovel

    shovel = load_shovel("prototype").froude_scaled(3.0, name="customer-3x")
    material = load_material("ore-1to7").froude_scaled(3.0, name="customer-ore")
    shovel_file = tmp_path / "customer.json"
    shovel_file.write_text(json.dumps(shovel.to_dict()))
    material_file = tmp_path / "ore.yaml"
    material_file.write_text("\n".join(f"{k}: {v!r}" for k, v in material.to_dict().items()))
    out = tmp_path / "customer.parquet"
    result = CliRunner().invoke(
        app,
        ["simulate", "--shovel", str(shovel_file), "--material", str(material_file),
         "--cycles", "6", "--duration", "7.5", "--dt", "0.125", "--out", str(out)],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    data = load_dataset(out)
    assert data.meta.shovel == shovel
    assert data.meta.material.name == "customer-ore"
    assert data.meta.material.cohesion == pytest.approx(material.cohesion)
    assert data.meta.dt == 0.125 and data.meta.extra["duration"] == 7.5
    assert data.cycle_lengths().tolist() == [61] * 6
    assert shovel.hoist_force_max is not None
    assert data.column("hoist_force_clean").max() <= shovel.hoist_force_max


def test_simulate_restores_the_callers_torch_threads(app: typer.Typer, tmp_path: Path) -> None:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        result = CliRunner().invoke(
            app, ["simulate", "--cycles", "2", "--out", str(tmp_path / "t.parquet")]
        )
        assert result.exit_code == 0, result.output
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
