"""`hpinn plot-cycle`: draw one simulated dig cycle as a PNG (the figure of docs/physics.md).

    hpinn plot-cycle --out docs/img/wk55-cycle.png

Needs matplotlib, the optional extra ``plot`` (``pip install 'hpinn[plot]'``; the ``dev``
extra has it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["plot_cycle_command", "register"]

HELP = (
    "Draw one simulated dig cycle (tip path over the pile with the handle, dipper and rope at "
    "t = 0, T/2, T; depth, loaded mass, hoist and crowd forces, F_t and F_n over time) and "
    "save it as a PNG. The cycle is cycle CYCLE of the clean dataset that `hpinn simulate` "
    "writes with the same --shovel, --material and --seed (12 s at 0.1 s). The figure of "
    "docs/physics.md: hpinn plot-cycle --out docs/img/wk55-cycle.png"
)


def plot_cycle_command(
    out: Annotated[
        Path, typer.Option("--out", help="PNG file to write (parent folders are created).")
    ],
    shovel: Annotated[
        str, typer.Option(help="Shovel: a shipped name (wk55, prototype) or a config file.")
    ] = "wk55",
    material: Annotated[
        str | None,
        typer.Option(
            help="Material: a shipped name (ore, ore-1to7) or a config file. Default: ore-1to7 "
            "for the prototype, ore for any other shovel."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Dataset seed, as `hpinn simulate --seed`.")] = 0,
    cycle: Annotated[int, typer.Option(min=0, help="Index of the cycle in that dataset.")] = 0,
) -> None:
    """Draw one simulated dig cycle and save it as a PNG (see `HELP`)."""
    # in the body: `hpinn --help` must not import torch (the simulator) or matplotlib
    import importlib.util

    import torch

    from hpinn.physics.config import ConfigError, load_material, load_shovel
    from hpinn.simulate.plot import find_cycle, plot_cycle
    from hpinn.simulate.simulator import SimulationConfig

    if importlib.util.find_spec("matplotlib") is None:
        raise typer.BadParameter(
            "plot-cycle needs matplotlib: pip install 'hpinn[plot]'", param_hint="--out"
        )
    torch.set_num_threads(1)
    try:
        shovel_config = load_shovel(shovel)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint="--shovel") from exc
    default = "ore-1to7" if shovel_config.name == "prototype" else "ore"
    try:
        material_config = load_material(material or default)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint="--material") from exc
    config = SimulationConfig(shovel=shovel_config, material=material_config, n_cycles=1, seed=seed)
    block, row = find_cycle(config, cycle)
    path = plot_cycle(block, row, config, out)
    fill = float(block.loaded_mass[row, -1]) / (
        material_config.density * shovel_config.dipper_capacity
    )
    typer.echo(
        f"wrote {path}: cycle {cycle}, peak hoist {float(block.hoist_force[row].max()):.4g} "
        f"N, final fill {100 * fill:.0f} %, depth max {float(block.depth[row].max()):.2f} m"
    )


def register(app: typer.Typer) -> None:
    """Add ``hpinn plot-cycle`` to ``app``."""
    app.command("plot-cycle", help=HELP, short_help="Draw one simulated dig cycle as a PNG.")(
        plot_cycle_command
    )
