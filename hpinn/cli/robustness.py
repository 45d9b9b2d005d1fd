"""`hpinn robustness`: the perturbation study of `hpinn.study.robustness`."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register", "robustness_command"]


def robustness_command(
    out: Annotated[Path, typer.Option("--out", help="Folder for robustness.json/.md and runs/.")],
    cycles: Annotated[int, typer.Option(help="Cycles of the simulated data.")] = 200,
    noise: Annotated[float, typer.Option(help="Noise fraction (0.05: ±5 %).")] = 0.05,
    epochs: Annotated[int, typer.Option(help="Most epochs per training run.")] = 60,
    patience: Annotated[int, typer.Option(help="Early-stopping patience.")] = 15,
    kinds: Annotated[
        str,
        typer.Option(
            help="Comma-separated model kinds; the suffix +id trains on the shovel identified "
            "from the samples out of the pile (hpinn train --identify), the suffix +idm on "
            "that shovel and the material identified from the samples in the pile (hpinn "
            "train --identify-material)."
        ),
    ] = "analytical,hpinn,analytical+id,hpinn+id",
    perturbations: Annotated[
        str | None, typer.Option(help="Comma-separated perturbation names (default: all).")
    ] = None,
    threads: Annotated[int, typer.Option(help="torch threads.")] = 1,
    seed: Annotated[int, typer.Option(help="Seed of the data and the training.")] = 0,
    family: Annotated[
        str,
        typer.Option(
            help="The data's trajectory family and F_n law: 'default' (the simulator's) or "
            "'crowd-first' (minimum-jerk crowd-first paths of varying duration and the "
            "lip-bearing F_n law, hpinn simulate --trajectory-family crowd-first "
            "--normal-law lip-bearing)."
        ),
    ] = "default",
) -> None:
    """Train on the same data with a perturbed shovel/material; report the latent R²."""
    from hpinn.study.robustness import PERTURBATIONS, RobustnessConfig, run_robustness

    names = tuple(PERTURBATIONS) if perturbations is None else tuple(
        p.strip() for p in perturbations.split(","))  # fmt: skip
    try:
        config = RobustnessConfig(n_cycles=cycles, noise=noise, epochs=epochs, patience=patience,
                                  kinds=tuple(k.strip() for k in kinds.split(",")),
                                  perturbations=names, threads=threads, seed=seed,
                                  family=family)  # fmt: skip
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    summary = run_robustness(config, out, log=lambda s: typer.echo(s, err=True))
    typer.echo((out / "robustness.md").read_text(encoding="utf-8"))
    typer.echo(f"{len(summary['rows'])} runs; wrote {out / 'robustness.json'}")


def register(app: typer.Typer) -> None:
    """Add ``hpinn robustness`` to ``app``."""
    app.command("robustness", help="Perturbation study: latents under a wrong shovel/material.")(
        robustness_command
    )
