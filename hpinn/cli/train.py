"""`hpinn train`: train a load model on a dataset file and write its checkpoint."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from hpinn.names import LrSchedule, TrainableKind

__all__ = ["register", "train_command"]


def _model_config(kind: str, hidden: int | None, alpha: float | None, eta: float | None,
                  regulariser: float | None, supervised: float | None,
                  motion_smoothing: float | None) -> Any:  # fmt: skip
    """The model's config dataclass with the options given on the command line."""
    from hpinn.models import MODEL_CONFIGS  # torch: not at import

    given = {"hidden": hidden, "alpha": alpha, "eta": eta, "regulariser": regulariser,
             "supervised": supervised, "motion_smoothing": motion_smoothing}  # fmt: skip
    applies = {
        "hpinn": set(given),
        "lstm": {"hidden", "regulariser"},
        "analytical": {"motion_smoothing"},
    }[kind]
    for name, value in given.items():
        if value is not None and name not in applies:
            option = "--" + name.replace("_", "-")
            raise typer.BadParameter(
                f"{option} does not apply to --model {kind}", param_hint=option
            )
    changes = {name: value for name, value in given.items() if value is not None}
    return MODEL_CONFIGS[kind](**changes)


def train_command(
    data: Annotated[
        Path,
        typer.Option(
            "--data",
            help="Dataset file (.parquet, or .csv with its .meta.json sidecar) with hoist_force "
            "and crowd_force columns. Its recorded train/test split is honoured.",
            exists=True,
            dir_okay=False,
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Run directory: the best checkpoint goes to OUT/checkpoint, the resume state "
            "to OUT/state, the per-epoch history to OUT/history.json.",
        ),
    ],
    model: Annotated[
        TrainableKind,
        typer.Option("--model", help="Model kind: the HPINN, or the LSTM or analytical baseline."),
    ] = "hpinn",
    epochs: Annotated[int, typer.Option(help="Most epochs (early stopping may end sooner).")] = 200,
    seed: Annotated[int, typer.Option(help="Seed of the weights and every shuffle.")] = 0,
    batch_size: Annotated[int, typer.Option(help="Cycles per optimiser step.")] = 32,
    lr: Annotated[float, typer.Option(help="Adam learning rate (paper: 1e-3).")] = 1e-3,
    lr_schedule: Annotated[
        LrSchedule, typer.Option(help="'constant' (paper) or 'cosine' decay to 5 % of --lr.")
    ] = "constant",
    patience: Annotated[
        int, typer.Option(help="Stop after this many epochs without a better validation score.")
    ] = 20,
    validation_fraction: Annotated[
        float, typer.Option(help="Share of the training cycles held out for early stopping.")
    ] = 0.1,
    max_train_cycles: Annotated[
        int | None, typer.Option(help="Train on a seeded subset of this many training cycles.")
    ] = None,
    weight_decay: Annotated[float, typer.Option(help="Adam weight decay (L2).")] = 0.0,
    grad_clip: Annotated[
        float, typer.Option(help="Clip the gradient norm to this; 0 disables clipping.")
    ] = 1.0,
    hidden: Annotated[
        int | None, typer.Option(help="LSTM/head width of the model (default: model's own).")
    ] = None,
    alpha: Annotated[float | None, typer.Option(help="HPINN: weight α of J_d (Eq. 15).")] = None,
    eta: Annotated[float | None, typer.Option(help="HPINN: weight η of J_e (Eq. 15).")] = None,
    regulariser: Annotated[
        float | None, typer.Option(help="Weight λ of the penalty λΣw² (Eq. 11).")
    ] = None,
    supervised: Annotated[
        float | None,
        typer.Option(help="HPINN: weight of the optional supervised motor-force MSE (0: off)."),
    ] = None,
    motion_smoothing: Annotated[
        float | None,
        typer.Option(
            help="HPINN/analytical: window (s) of the denoiser (least-squares fusion of psi, r "
            "and their measured derivatives) applied before the physics terms (0: off; "
            "default: the model's own, 2.0, as the shipped checkpoint)."
        ),
    ] = None,
    threads: Annotated[
        int | None, typer.Option(help="torch threads (default: torch's own choice).")
    ] = None,
    name: Annotated[
        str | None, typer.Option(help="Model name in the manifest (default <shovel>-<kind>).")
    ] = None,
    version: Annotated[str, typer.Option(help="Version label in the manifest.")] = "1",
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue the interrupted run in --out.")
    ] = False,
) -> None:
    """Train a load model (HPINN, LSTM baseline, or fit the analytical baseline)."""
    # in the body: `hpinn --help` must not import torch
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from hpinn.data import load_dataset
    from hpinn.train import TrainConfig, fit
    from hpinn.train.config import Progress as EpochProgress

    console = Console(stderr=True)
    try:
        config = TrainConfig(
            model_kind=model,
            model=_model_config(
                model, hidden, alpha, eta, regulariser, supervised, motion_smoothing
            ),
            epochs=epochs,
            batch_size=batch_size,
            learning_rate=lr,
            lr_schedule=lr_schedule,
            weight_decay=weight_decay,
            grad_clip=grad_clip if grad_clip > 0 else None,
            seed=seed,
            patience=patience,
            validation_fraction=validation_fraction,
            max_train_cycles=max_train_cycles,
            threads=threads,
            name=name,
            version=version,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    dataset = load_dataset(data)
    console.print(f"[bold]hpinn train[/] {model} on {dataset!r}")
    with Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[terms]}"),
        console=console,
        transient=False,
    ) as bar:
        task = bar.add_task("epochs", total=1 if model == "analytical" else epochs, terms="")

        def on_epoch(p: EpochProgress) -> None:
            terms = " ".join(f"{k}={v:.3g}" for k, v in p.loss.items())
            val = p.validation
            terms += f" | val score={val['score']:.4f} R² hoist={val['hoist_r2']:.4f}"
            terms += f" crowd={val['crowd_r2']:.4f}" + (" *" if p.improved else "")
            bar.update(task, completed=p.epoch, terms=terms)

        result = fit(config, dataset, out, progress=on_epoch, resume=resume)
        bar.update(task, completed=bar.tasks[0].total)
    test = result.metrics.get("test")
    console.print(
        f"checkpoint: {result.checkpoint_path} (best epoch {result.best_epoch}, "
        f"{result.epochs_run} epochs, {'stopped early, ' if result.stopped_early else ''}"
        f"{result.elapsed_s:.1f} s)"
    )
    if test is not None:
        from hpinn.evaluate.report import EvaluationReport

        console.print(EvaluationReport.from_dict(test).to_markdown("Test metrics"))
    typer.echo(json.dumps({"checkpoint": str(result.checkpoint_path), "epochs": result.epochs_run}))


def register(app: typer.Typer) -> None:
    """Add ``hpinn train`` to ``app``."""
    app.command("train", help="Train a load model on a dataset and write its checkpoint.")(
        train_command
    )
