"""`hpinn evaluate`: metrics of a checkpoint on a dataset, as JSON and a Markdown table.

For a calibrated checkpoint (``hpinn calibrate``) and data with the true latents, the report
also gives the coverage and mean width of each latent's interval (JSON ``intervals``, a
Markdown table): F_t and F_n on the samples in the pile, the loaded mass on all.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import typer

__all__ = ["evaluate_command", "register"]

Split = Literal["test", "train", "all"]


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
        Split,
        typer.Option(
            help="Cycles to evaluate: 'test' (the dataset's recorded test split; for a file "
            "without one, the test cycles its training run drew, else all cycles), 'train', "
            "or 'all'."
        ),
    ] = "test",
    batch_size: Annotated[int, typer.Option(help="Cycles per forward pass.")] = 256,
) -> None:
    """Evaluate a checkpoint: R² (mean per cycle), MAE and RMSE per channel, in SI units."""
    # in the body: `hpinn --help` must not import torch
    from hpinn.checkpoint import load_checkpoint, read_manifest
    from hpinn.data import load_dataset
    from hpinn.evaluate.report import evaluate_model, write_report
    from hpinn.robot import ROBOT_KIND

    manifest = read_manifest(checkpoint)
    if manifest.kind == ROBOT_KIND:
        from hpinn.cli._robot import evaluate_robot_checkpoint

        evaluate_robot_checkpoint(
            checkpoint=checkpoint, data=data, out=out, split=split, manifest=manifest
        )
        return
    from hpinn.guards import configuration_differences

    loaded = load_checkpoint(checkpoint)
    dataset = load_dataset(data)
    foreign = dataset.meta.foreign_report()
    if foreign is not None:
        typer.echo(f"note: {data}: {foreign}", err=True)
    identification = loaded.manifest.training.get("identification") or {}
    for message in configuration_differences(
        loaded.manifest.shovel, loaded.manifest.material, dataset.meta.shovel,
        dataset.meta.material, believed_shovel=identification.get("believed_shovel"),
        believed_material=identification.get("believed_material"),
    ):  # fmt: skip
        typer.echo(f"warning: {message}", err=True)
    if identification:
        what = "shovel and material were" if "material" in identification else "shovel was"
        typer.echo(f"note: the checkpoint's {what} identified from its training data "
                   "(hpinn train --identify); the model predicts with it, not the file's",
                   err=True)  # fmt: skip
    recorded = dataset.meta.split
    drawn = loaded.manifest.training.get("split") or {}
    if (
        split != "all"
        and recorded is None
        and drawn.get("source") == "drawn"
        and (loaded.manifest.data_fingerprint == dataset.fingerprint)
    ):
        # the file records no split: use the test cycles the training run drew and held out
        held = set(drawn.get("test", []))
        ids = tuple(c for c in dataset.cycle_ids if (c in held) == (split == "test"))
        used = f"{split} (drawn by training)"
    elif split == "all" or recorded is None:
        ids = dataset.cycle_ids
        used = "all"
    else:
        ids = recorded.test if split == "test" else recorded.train
        used = split
    batch = dataset.to_batch(ids)
    report = evaluate_model(
        loaded.model,
        batch,
        chunk_size=batch_size,
        info={
            "checkpoint": str(checkpoint),
            "model": f"{loaded.manifest.kind} {loaded.manifest.name} v{loaded.manifest.version}",
            "data": str(data),
            "split": used,
            "noise": dataset.meta.noise,
        },
    )
    table = _interval_coverage(loaded, batch, batch_size)
    if table is not None:
        report.info["intervals"] = table
    json_path, md_path = write_report(report, out, title=f"Evaluation of {loaded.manifest.name}")
    text = report.to_markdown(f"Evaluation of {loaded.manifest.name}")
    if table is not None:
        extra = _coverage_markdown(table)
        md_path.write_text(md_path.read_text(encoding="utf-8") + "\n" + extra, encoding="utf-8")
        text += "\n\n" + extra
    typer.echo(text)
    typer.echo(f"wrote {json_path} and {md_path}")


def _interval_coverage(loaded: Any, batch: Any, batch_size: int) -> dict[str, Any] | None:
    """Coverage and mean width of the calibrated intervals (None: uncalibrated, or no truth)."""
    from hpinn.cli.predict import case_type_record
    from hpinn.uncertainty import calibration_of, coverage_report, dataset_report

    cal = calibration_of(loaded.manifest)
    if cal is None or batch.loaded_mass is None:
        return None
    report = dataset_report(loaded.model, batch, cal, chunk_size=batch_size)
    types = case_type_record(report.case_types)
    return {"level": cal.level, "latents": coverage_report(report.intervals, batch),
            **({"case_types": types} if types else {})}  # fmt: skip


def _coverage_markdown(table: dict[str, Any]) -> str:
    lines = [f"### Latent intervals (nominal {table['level']:.0%})", "",
             "| latent | coverage | mean width | samples |", "|---|---:|---:|---:|"]  # fmt: skip
    for name, row in table["latents"].items():
        lines.append(f"| {name} | {row['coverage']:.3f} | {row['mean_width']:.4g} | "
                     f"{row['samples']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def register(app: typer.Typer) -> None:
    """Add ``hpinn evaluate`` to ``app``."""
    app.command("evaluate", help="Evaluate a checkpoint on a dataset; write JSON and Markdown.")(
        evaluate_command
    )
