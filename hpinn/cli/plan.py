"""`hpinn plan`: score and rank candidate dig trajectories on a pile, print the table."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["plan_command", "register"]


def plan_command(
    pile: Annotated[
        Path,
        typer.Option(
            "--pile",
            help="Pile surface: CSV profile x,y (m), or heightmap .npz (heights, x0, z0, dx, dz"
            "[, swing]) or .npy (with --grid).",
            exists=True,
            dir_okay=False,
        ),
    ],
    candidates: Annotated[
        Path,
        typer.Option(
            "--candidates",
            help="Parquet/CSV table in the dataset layout: cycle_id, t and psi, r (joint) or "
            "tip_x, tip_y (tip); one candidate per cycle_id.",
            exists=True,
            dir_okay=False,
        ),
    ],
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            "--checkpoint",
            help="Checkpoint directory; default: the shipped model.",
            file_okay=False,
        ),
    ] = None,
    objective: Annotated[
        str,
        typer.Option(help="energy_per_tonne, energy, duration or peak_hoist_force."),
    ] = "energy_per_tonne",
    swing: Annotated[
        float | None, typer.Option(help="Swing angle of the digging plane (rad), heightmaps.")
    ] = None,
    grid: Annotated[str | None, typer.Option(help="x0,z0,dx,dz (m) of a .npy heightmap.")] = None,
    top: Annotated[int, typer.Option(help="Rows of the printed table (0: all).")] = 20,
    plot: Annotated[
        Path | None, typer.Option(help="Write a PNG of the best candidates over the pile.")
    ] = None,
    plot_best: Annotated[int, typer.Option(help="Candidates drawn in the plot.")] = 5,
) -> None:
    """Rank candidate trajectories by energy per tonne (or another objective) on a pile."""
    from hpinn.checkpoint import default_checkpoint_path
    from hpinn.inference import Predictor
    from hpinn.physics.config import MaterialConfig, ShovelConfig
    from hpinn.planner import OBJECTIVES, CandidateError, score_candidates
    from hpinn.planner.io import PlannerFileError, load_candidates, load_pile, plot_candidates

    if objective not in OBJECTIVES:
        raise typer.BadParameter(
            f"must be one of {', '.join(OBJECTIVES)}", param_hint="--objective"
        )
    grid_values = None
    if grid is not None:
        try:
            grid_values = [float(v) for v in grid.split(",")]
        except ValueError as exc:
            raise typer.BadParameter("give four numbers x0,z0,dx,dz", param_hint="--grid") from exc
    try:
        surface = load_pile(pile, swing=swing, grid=grid_values)
        items = load_candidates(candidates)
    except PlannerFileError as exc:
        raise typer.BadParameter(str(exc)) from exc
    predictor = Predictor.from_checkpoint(checkpoint or default_checkpoint_path())
    shovel = ShovelConfig.from_dict(predictor.manifest.shovel)
    material = MaterialConfig.from_dict(predictor.manifest.material)
    try:
        result = score_candidates(
            predictor.predict, items, surface, shovel=shovel, material=material, objective=objective
        )
    except CandidateError as exc:
        raise typer.BadParameter(str(exc), param_hint="--candidates") from exc
    by_id = {c.id: c for c in result.candidates}
    typer.echo(
        "| rank | id | feasible | energy_per_tonne (kJ/t) | energy (MJ) | payload (t) | fill | "
        "peak hoist (kN) | peak crowd (kN) | duration (s) | violations |"
    )
    typer.echo("|---|---|---|---|---|---|---|---|---|---|---|")
    rows = result.ranking if top <= 0 else result.ranking[:top]
    for k, cid in enumerate(rows, start=1):
        c = by_id[cid]
        ept = f"{c.energy_per_tonne / 1e3:.1f}" if c.energy_per_tonne is not None else "n/a"
        kinds = ", ".join(sorted({v.kind for v in c.violations})) or "-"
        typer.echo(
            f"| {k} | {cid} | {'yes' if c.feasible else 'no'} | {ept} | {c.energy / 1e6:.2f} | "
            f"{c.payload / 1e3:.1f} | {c.fill:.2f} | {c.peak_hoist_force / 1e3:.0f} | "
            f"{c.peak_crowd_force / 1e3:.0f} | {c.duration:.1f} | {kinds} |"
        )
    feasible = sum(c.feasible for c in result.candidates)
    typer.echo(f"{len(result.candidates)} candidates, {feasible} feasible; objective {objective}")
    if plot is not None:
        path = plot_candidates(surface, result.candidates, result.ranking, plot, best=plot_best)
        typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add ``hpinn plan`` to ``app``."""
    app.command("plan", help="Score and rank candidate dig trajectories on a pile.")(plan_command)
