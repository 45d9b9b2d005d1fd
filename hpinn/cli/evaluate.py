"""`hpinn evaluate`: metrics of a checkpoint on a dataset, as JSON and a Markdown table."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["evaluate_command", "register"]

_SPLITS = ("test", "train", "all")


def evaluate_command(
    checkpoint: Annotated[
        Path,
        typer.Option(
            "--checkpoint",
            help="Checkpoint directory (manifest.json + model.safetensors); sha256 verified.",
            exists=True,
            file_okay=False,
        ),
    ],
    data: Annotated[
        Path,
        typer.Option(
            "--data",
            help="Dataset file with hoist_force and crowd_force (and, for synthetic data, the "
            "latent and *_clean columns).",
            exists=True,
            dir_okay=False,
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out", help="Report path stem: writes OUT.json and OUT.md (a suffix is dropped)."
        ),
    ] = Path("report"),
    split: Annotated[
        str,
        typer.Option(
            help="Cycles to evaluate: 'test' (the dataset's recorded test split; all cycles "
            "when it has none), 'train', or 'all'."
        ),
    ] = "test",
    batch_size: Annotated[int, typer.Option(help="Cycles per forward pass.")] = 256,
) -> None:
    """Evaluate a checkpoint: R² (mean per cycle), MAE and RMSE per channel, in SI units."""
    from hpinn.checkpoint import load_checkpoint
    from hpinn.data import load_dataset
    from hpinn.evaluate.report import evaluate_model, write_report

    if split not in _SPLITS:
        raise typer.BadParameter(f"must be one of {', '.join(_SPLITS)}", param_hint="--split")
    from hpinn.checkpoint import read_manifest
    from hpinn.robot import ROBOT_KIND

    manifest = read_manifest(checkpoint)
    if manifest.kind == ROBOT_KIND:
        from hpinn.cli._robot import evaluate_robot_checkpoint

        evaluate_robot_checkpoint(
            checkpoint=checkpoint, data=data, out=out, split=split, manifest=manifest
        )
        return
    loaded = load_checkpoint(checkpoint)
    dataset = load_dataset(data)
    recorded = dataset.meta.split
    if split == "all" or recorded is None:
        ids = dataset.cycle_ids
        used = "all"
    else:
        ids = recorded.test if split == "test" else recorded.train
        used = split
    report = evaluate_model(
        loaded.model,
        dataset.to_batch(ids),
        chunk_size=batch_size,
        info={
            "checkpoint": str(checkpoint),
            "model": f"{loaded.manifest.kind} {loaded.manifest.name} v{loaded.manifest.version}",
            "data": str(data),
            "split": used,
            "noise": dataset.meta.noise,
        },
    )
    json_path, md_path = write_report(report, out, title=f"Evaluation of {loaded.manifest.name}")
    typer.echo(report.to_markdown(f"Evaluation of {loaded.manifest.name}"))
    typer.echo(f"wrote {json_path} and {md_path}")


def register(app: typer.Typer) -> None:
    """Add ``hpinn evaluate`` to ``app``."""
    app.command("evaluate", help="Evaluate a checkpoint on a dataset; write JSON and Markdown.")(
        evaluate_command
    )
