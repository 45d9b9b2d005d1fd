"""`hpinn simulate`: write a synthetic dataset of dig cycles (Parquet or CSV).

Example (the paper's dataset at ±10 % noise)::

    hpinn simulate --shovel wk55 --cycles 1000 --noise 0.10 --seed 0 --out data/wk55-n10.parquet
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register", "simulate_command"]

HELP = (
    "Simulate synthetic dig cycles and write them as a dataset file. Random ore piles and "
    "sixth-order polynomial tip paths (Eq. 16) run through the shovel's physics (inverse "
    "kinematics, McKyes resistance, swept-volume loading, inverse dynamics with the growing "
    "load) and a hidden normal-resistance law (--trajectory-family and --normal-law pick a second "
    "family: crowd-first minimum-jerk paths of varying duration, an F_n not proportional to "
    "F_t); cycles that break a drive limit of the shovel "
    "are resampled and the count is printed. The metadata records shovel, material, dt, noise, "
    "seed, generator version and the train/test split."
)

# The material each shipped shovel is paired with (Froude similarity: the prototype digs the
# ore with cohesion / 7).
_DEFAULT_MATERIAL = {"prototype": "ore-1to7"}


def simulate_command(
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Output file. The extension picks the format: .parquet (or .pq) with the "
            "metadata inside, or .csv with the metadata in OUT.meta.json next to it. Parent "
            "folders are created; an existing file is replaced.",
            dir_okay=False,
        ),
    ],
    shovel: Annotated[
        str,
        typer.Option(
            help="Shovel: a shipped name (wk55, prototype) or a TOML/JSON/YAML config file."
        ),
    ] = "wk55",
    material: Annotated[
        str | None,
        typer.Option(
            help="Material: a shipped name (ore, ore-1to7) or a TOML/JSON/YAML config file. "
            "Default: ore-1to7 for the prototype, ore for any other shovel."
        ),
    ] = None,
    cycles: Annotated[
        int, typer.Option(min=1, help="Number of dig cycles (the paper: 1000).")
    ] = 1000,
    noise: Annotated[
        float,
        typer.Option(
            help="Noise amplitude as a FRACTION in [0, 1): 0.10 means ±10 %, i.e. every "
            "position, velocity, acceleration and motor-force sample becomes x(1 + e), "
            "e ~ U(-0.10, 0.10). Depth and the latent truths stay clean."
        ),
    ] = 0.0,
    seed: Annotated[
        int,
        typer.Option(
            help="Seed of every random draw. The same seed gives the same clean cycles at "
            "every noise level and the same file bytes."
        ),
    ] = 0,
    duration: Annotated[
        float, typer.Option(help="Duration of a cycle in s (the paper: 12 s).")
    ] = 12.0,
    dt: Annotated[
        float,
        typer.Option(
            help="Sampling interval in s (the paper: 0.1 s); duration must be a "
            "whole multiple of it."
        ),
    ] = 0.1,
    test_fraction: Annotated[
        float,
        typer.Option(
            help="Share of the cycles in the test split recorded in the metadata (the "
            "paper: 0.2, i.e. 800/200)."
        ),
    ] = 0.2,
    scenario: Annotated[
        str,
        typer.Option(
            help="Named scenario: 'classic' (the paper's physics) or 'field' (material varying "
            "along the face with fragments, a fill law with spillage and bulking, drive "
            "friction, sensor lag of the motor forces: hpinn.simulate.field)."
        ),
    ] = "classic",
    trajectory_family: Annotated[
        str,
        typer.Option(
            "--trajectory-family",
            help="Tip-path family: 'sextic' (one sextic of time per cycle, Eq. 16, every cycle "
            "--duration long) or 'crowd-first' (minimum-jerk path through a crowd-first and a "
            "hoist-dominant via point, each cycle 75-100 % of --duration: "
            "hpinn.simulate.families).",
        ),
    ] = "sextic",
    normal_law: Annotated[
        str,
        typer.Option(
            "--normal-law",
            help="Hidden normal-resistance law: 'fill-compaction' (F_t (0.2 + 0.6 fill) + a "
            "compaction term) or 'lip-bearing' (cot(cutting angle) x fill x depth x (cohesion "
            "+ weight) / (1 + Froude number), not proportional to F_t: "
            "hpinn.simulate.families).",
        ),
    ] = "fill-compaction",
) -> None:
    """Simulate dig cycles and write them as a dataset file (see `HELP`)."""
    # in the body: `hpinn --help` must not import torch
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn
    from rich.table import Table

    from hpinn.data import write_dataset
    from hpinn.data.io import CSV_SUFFIXES, PARQUET_SUFFIXES
    from hpinn.physics.config import ConfigError, load_material, load_shovel
    from hpinn.simulate import DRIVE_QUANTITIES, SimulationConfig, SimulationError, simulate

    console = Console()
    if out.suffix.lower() not in (*PARQUET_SUFFIXES, *CSV_SUFFIXES):
        raise typer.BadParameter(
            f"unsupported extension {out.suffix!r}; use .parquet, .pq or .csv", param_hint="--out"
        )
    if not 0.0 <= noise < 1.0:
        raise typer.BadParameter(
            f"{noise} is not a fraction in [0, 1); give ±10 % as 0.10", param_hint="--noise"
        )
    try:
        shovel_config = load_shovel(shovel)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint="--shovel") from exc
    material_name = material or _DEFAULT_MATERIAL.get(shovel_config.name, "ore")
    try:
        material_config = load_material(material_name)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint="--material") from exc
    from hpinn.simulate.field import scenario as named_scenario

    try:
        effects = named_scenario(scenario)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--scenario") from exc
    try:
        config = SimulationConfig(
            shovel=shovel_config,
            material=material_config,
            n_cycles=cycles,
            duration=duration,
            dt=dt,
            noise=noise,
            seed=seed,
            test_fraction=test_fraction,
            field=effects,
            trajectory_family=trajectory_family,
            normal_law=normal_law,
        )
    except ValueError as exc:
        hint = (
            "--trajectory-family"
            if "trajectory_family" in str(exc)
            else "--normal-law"
            if "normal_law" in str(exc)
            else None
        )
        raise typer.BadParameter(str(exc), param_hint=hint) from exc

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task(f"simulating {shovel_config.name} cycles", total=cycles)

        def advance(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        try:
            result = simulate(config, progress=advance)
        except SimulationError as exc:
            console.print(f"[red]error:[/red] {exc}")
            raise typer.Exit(code=1) from exc
    path = write_dataset(result.dataset, out)

    console.print(
        f"wrote {result.dataset.n_cycles} cycles ({result.dataset.n_samples} samples) to "
        f"{path} in {result.elapsed_s:.1f} s; noise ±{100 * noise:g} %, seed {seed}, "
        f"split {len(result.dataset.meta.split.train) if result.dataset.meta.split else 0}"
        f"/{len(result.dataset.meta.split.test) if result.dataset.meta.split else 0}"
    )
    console.print(
        f"resampled {result.resamples} infeasible draws of {result.candidates} "
        f"({100 * result.resample_rate:.1f} %); rejections: "
        f"{result.report.describe_rejections()}"
    )
    table = Table(title="drive peaks of the kept cycles")
    for column in ("quantity", "peak", "limit", "use"):
        table.add_column(column, justify="right" if column != "quantity" else "left")
    peaks = result.report.peak_values()
    limits = result.report.limit_values()
    for name, (_, unit) in DRIVE_QUANTITIES.items():
        limit = limits[name]
        table.add_row(
            name,
            f"{peaks[name]:.4g} {unit}",
            "-" if limit is None else f"{limit:.4g} {unit}",
            "-" if limit is None else f"{100 * peaks[name] / limit:.0f} %",
        )
    console.print(table)
    console.print(f"fingerprint {result.dataset.fingerprint}")


def register(app: typer.Typer) -> None:
    """Add ``simulate`` to ``app``."""
    app.command("simulate", help=HELP)(simulate_command)
