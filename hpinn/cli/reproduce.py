"""`hpinn reproduce`: the paper's synthetic study end to end (hpinn.study)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register", "reproduce_command"]


def _noise_options(text: str) -> tuple[object, ...]:
    """``--noise-options`` JSON -> a tuple of `hpinn.study.NoiseOptions`."""
    import json

    from hpinn.study import NoiseOptions

    hint = "--noise-options"
    try:
        given = json.loads(text)
    except json.JSONDecodeError as exc:
        raise typer.BadParameter(f"not JSON: {exc}", param_hint=hint) from exc
    if not isinstance(given, dict):
        raise typer.BadParameter("a JSON object {noise: {options}}", param_hint=hint)
    out = []
    for noise, fields in given.items():
        try:
            out.append(NoiseOptions(noise=float(noise), **fields))
        except (TypeError, ValueError) as exc:
            raise typer.BadParameter(f"{noise}: {exc}", param_hint=hint) from exc
    return tuple(out)


def reproduce_command(
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Output folder: data/, runs/, study.json, README.md (the tables) and PNG plots. "
            "Reruns reuse the datasets and finished runs found there. Default: reports "
            "(reports/_quick with --quick, so a smoke test never overwrites the full study).",
        ),
    ] = None,
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="Smoke-test settings: 40 cycles, 3 noise levels, 2 epochs (under a minute).",
        ),
    ] = False,
    epochs: Annotated[
        int | None,
        typer.Option(help="Most epochs of every full-size HPINN and LSTM run (default 200)."),
    ] = None,
    cycles: Annotated[
        int | None, typer.Option(help="Cycles per simulated dataset (default 1000).")
    ] = None,
    patience: Annotated[int | None, typer.Option(help="Early-stopping patience.")] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads.")] = None,
    seed: Annotated[int | None, typer.Option(help="Training seed (default 0).")] = None,
    noise_options: Annotated[
        str | None,
        typer.Option(
            "--noise-options",
            help='The HPINN\'s own options at some noise levels, as JSON: {"0.25": '
            '{"hpinn": {HPINNConfig fields}, "epochs": N, "batch_size": N, '
            '"lr_schedule": S, "patience": N, "weight_average_epochs": T}} '
            "(hpinn.study.NoiseOptions; default: the same options at every level).",
        ),
    ] = None,
    motion_smoothing: Annotated[
        float | None,
        typer.Option(
            help="Motion-smoothing window (s) of the HPINN and the analytical method, the same "
            "at every noise level (default 2.0; 0: off)."
        ),
    ] = None,
) -> None:
    """Reproduce the paper's study: Tables 1-3, a Table-5-style comparison, the
    sample-efficiency curve and Figures 9-11, written to --out."""
    # in the body: `hpinn --help` must not import torch
    import dataclasses
    import importlib.util

    from hpinn.study import StudyConfig, run_study

    if importlib.util.find_spec("matplotlib") is None:  # checked before hours of training
        raise typer.BadParameter(
            "the study draws its figures with matplotlib: pip install 'hpinn[plot]'"
        )
    config = StudyConfig.quick() if quick else StudyConfig()
    changes: dict[str, object] = {}
    if epochs is not None:
        changes.update(hpinn_epochs=epochs, lstm_epochs=epochs)
    if cycles is not None:
        changes["n_cycles"] = cycles
    if patience is not None:
        changes["patience"] = patience
    if threads is not None:
        changes["threads"] = threads
    if seed is not None:
        changes["train_seed"] = seed
    if motion_smoothing is not None:
        if motion_smoothing < 0:
            raise typer.BadParameter("must be >= 0", param_hint="--motion-smoothing")
        changes["motion_smoothing"] = motion_smoothing
    if noise_options is not None:
        changes["noise_options"] = _noise_options(noise_options)
    try:
        config = dataclasses.replace(config, **changes)  # type: ignore[arg-type]
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if out is None:
        out = Path("reports/_quick") if quick else Path("reports")
    result = run_study(config, out, log=typer.echo)
    typer.echo(f"wrote {', '.join(str(p) for p in result.files)}")


def register(app: typer.Typer) -> None:
    """Add ``hpinn reproduce`` to ``app``."""
    app.command("reproduce", help="Run the paper's synthetic study end to end.")(reproduce_command)
