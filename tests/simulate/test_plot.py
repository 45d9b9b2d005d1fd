"""`hpinn plot-cycle` remakes the figure of docs/physics.md (a documented command)."""

from __future__ import annotations

from pathlib import Path

import torch
from typer.testing import CliRunner

from hpinn.cli import build_app
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate import SimulationConfig, simulate
from hpinn.simulate.plot import find_cycle

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_plot_cycle_writes_a_png_of_the_requested_cycle(tmp_path: Path) -> None:
    out = tmp_path / "img" / "cycle.png"
    args = ["plot-cycle", "--out", str(out), "--shovel", "wk55", "--seed", "4", "--cycle", "1"]
    result = CliRunner().invoke(build_app(), args)
    assert result.exit_code == 0, result.output
    data = out.read_bytes()
    assert data.startswith(PNG_SIGNATURE)
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width > 1000 and height > 500  # the 16 x 8.5 in figure at 110 dpi
    assert f"wrote {out}: cycle 1" in result.output


def test_the_plotted_cycle_is_the_datasets_cycle() -> None:
    """The figure shows cycle k of the file `hpinn simulate` writes with the same seed."""
    config = SimulationConfig(
        shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=3, seed=4
    )
    data = simulate(config).dataset
    block, row = find_cycle(config, 2)
    cycle = data.cycle("2")
    for name in ("psi", "r", "depth", "hoist_force", "normal_resistance", "loaded_mass"):
        torch.testing.assert_close(
            getattr(block, name)[row], torch.from_numpy(cycle[name].copy()), rtol=0, atol=0
        )


def test_help_documents_every_option() -> None:
    result = CliRunner().invoke(build_app(), ["plot-cycle", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    for option in ("--out", "--shovel", "--material", "--seed", "--cycle"):
        assert option in result.output, option
    assert "docs/img/wk55-cycle.png" in result.output
