"""`hpinn predict`: every output of a checkpoint, per sample, for a whole dataset (offline).

    hpinn predict --checkpoint DIR --data FILE --out FILE.parquet

Writes one row per sample of the data, cycle by cycle in time order: ``cycle_id``, ``t``, ``depth``,
the predicted ``hoist_force`` and ``crowd_force``, the latents ``tangential_resistance``,
``normal_resistance`` and ``loaded_mass``, the energies ``kinetic_energy`` and
``potential_energy`` (a column is left out when the model does not estimate it: the LSTM has
no latents), and, when the data has measured motor forces, ``hoist_force_measured`` and
``crowd_force_measured`` with a per-sample ``consistency_warning`` flag (True on the cycles the
physics-consistency guard flags). The warnings of `hpinn.guards` (the checkpoint's shovel or
material against the data's; cycles whose motor forces the model explains far worse than
its validation data) go to stderr and into the Parquet key-value metadata ``hpinn_predict``
(JSON: checkpoint, model, data, warnings). When the checkpoint is calibrated (``hpinn
calibrate``, `hpinn.uncertainty`), each latent also gets ``<latent>_lower`` and
``<latent>_upper`` columns: its calibrated interval (90 % by default, ``--level``; the
level is in the metadata); ``--no-intervals`` skips them (they cost one forward pass per
perturbed configuration). An uncalibrated checkpoint writes no interval columns and says so.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["predict_command", "register"]

_OUTPUTS = ("hoist_force", "crowd_force", "tangential_resistance", "normal_resistance",
            "loaded_mass", "kinetic_energy", "potential_energy")  # fmt: skip


def predict_command(
    checkpoint: Annotated[
        Path,
        typer.Option("--checkpoint", help="Checkpoint directory (sha256 verified).",
                     exists=True, file_okay=False),
    ],
    data: Annotated[
        Path,
        typer.Option("--data", help="Dataset file (.parquet, or .csv with its .meta.json); "
                     "motor forces optional.", exists=True, dir_okay=False),
    ],
    out: Annotated[Path, typer.Option("--out", help="Output Parquet file (one row per sample).")],
    batch_size: Annotated[int, typer.Option(help="Cycles per forward pass.")] = 256,
    intervals: Annotated[bool, typer.Option("--intervals/--no-intervals",
                         help="Write the latents' calibrated intervals (calibrated "
                         "checkpoints only).")] = True,
    level: Annotated[float | None, typer.Option(help="Interval level: one the checkpoint is "
                     "calibrated at (0.5, 0.8, 0.9, 0.95); default its own (0.9).")] = None,
) -> None:  # fmt: skip
    """Predict every sample of a dataset with a checkpoint and write a Parquet table."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hpinn.checkpoint import load_checkpoint
    from hpinn.data import load_dataset
    from hpinn.evaluate.report import predict_batch
    from hpinn.guards import configuration_differences, consistency_check

    if out.suffix not in (".parquet", ".pq"):
        raise typer.BadParameter("the output is a Parquet file: end it in .parquet",
                                 param_hint="--out")  # fmt: skip
    if batch_size < 1:
        raise typer.BadParameter("must be >= 1", param_hint="--batch-size")
    loaded = load_checkpoint(checkpoint)
    manifest = loaded.manifest
    dataset = load_dataset(data)
    warnings: list[str] = []
    foreign = dataset.meta.foreign_report()
    if foreign is not None:
        typer.echo(f"note: {data}: {foreign}", err=True)
    warnings += configuration_differences(
        manifest.shovel, manifest.material, dataset.meta.shovel, dataset.meta.material,
        believed_shovel=(manifest.training.get("identification") or {}).get("believed_shovel"),
        believed_material=(manifest.training.get("identification") or {}).get(
            "believed_material"),
    )  # fmt: skip
    batch = dataset.to_batch()
    pred = predict_batch(loaded.model, batch, chunk_size=batch_size)
    mask = batch.mask.numpy()
    columns: dict[str, Any] = {
        "cycle_id": np.repeat(np.asarray(batch.cycle_ids, dtype=object), mask.sum(axis=1)),
        "t": np.concatenate([c["t"] for c in dataset.cycles()]),
        "depth": batch.depth.double().numpy()[mask],
    }
    for name in _OUTPUTS:
        value = getattr(pred, name)
        if value is not None:
            columns[name] = value.detach().double().numpy()[mask]
    interval_info = _interval_columns(loaded, batch, mask, columns, intervals, level, batch_size)
    if batch.motor_forces is not None:
        measured = batch.motor_forces.double().numpy()
        predicted = pred.motor_forces.detach().double().numpy()
        depth = batch.depth.double().numpy()
        flag = np.zeros(mask.shape, dtype=bool)
        validation = manifest.metrics.get("validation")
        for i, cycle in enumerate(batch.cycle_ids):
            m = mask[i]
            found = consistency_check(predicted[i, m], measured[i, m], depth[i, m], validation)
            if found:
                flag[i] = True
                warnings += [f"cycle {cycle}: {text}" for text in found]
        columns["hoist_force_measured"] = measured[..., 0][mask]
        columns["crowd_force_measured"] = measured[..., 1][mask]
        columns["consistency_warning"] = flag[mask]
    info = {"checkpoint": str(checkpoint), "data": str(data), "warnings": warnings,
            "intervals": interval_info,
            "model": f"{manifest.kind} {manifest.name} v{manifest.version}"}  # fmt: skip
    table = pa.table(columns).replace_schema_metadata({"hpinn_predict": json.dumps(info)})
    out.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, out)
    for text in warnings:
        typer.echo(f"warning: {text}", err=True)
    typer.echo(json.dumps({"out": str(out), "rows": table.num_rows, "warnings": len(warnings)}))


def _interval_columns(
    loaded: Any, batch: Any, mask: Any, columns: dict[str, Any], wanted: bool,
    level: float | None, batch_size: int,
) -> dict[str, Any] | None:  # fmt: skip
    """Add ``<latent>_lower`` / ``_upper`` columns; returns the metadata record (or None)."""
    from hpinn.uncertainty import calibration_of, dataset_report

    if not wanted:
        return None
    cal = calibration_of(loaded.manifest)
    if cal is None:
        typer.echo("note: the checkpoint is not calibrated: no interval columns (run "
                   "`hpinn calibrate` on simulated data first)", err=True)  # fmt: skip
        return None
    try:
        report = dataset_report(loaded.model, batch, cal, level=level, chunk_size=batch_size)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--level") from exc
    found = report.intervals
    for name, iv in found.items():
        columns[f"{name}_lower"] = iv.lower[mask]
        columns[f"{name}_upper"] = iv.upper[mask]
    types = case_type_record(report.case_types)
    return {"level": cal.level if level is None else level, "latents": sorted(found),
            **({"case_types": types} if types else {})}  # fmt: skip


def case_type_record(case_types: dict[str, Any]) -> dict[str, Any]:
    """The file's case type per gated latent (`hpinn.uncertainty.dataset_report`, one case:
    the file), as JSON; a ``biased`` one is also noted on stderr: the data's motor forces
    point at a latent shift that the model's configuration does not explain."""
    out: dict[str, Any] = {}
    for name, found in case_types.items():
        if not found:
            continue
        kind, z, gate = found[0]
        out[name] = {"type": kind, "z": z, "gate": gate}
        if kind == "biased":
            typer.echo(f"note: {name}: the file's motor forces point at a shift of this latent "
                       f"that the model's shovel and material do not explain (case statistic "
                       f"Z = {z:.2f} > {gate:.2f}): its intervals are the calibration's wide, "
                       "'biased' ones", err=True)  # fmt: skip
    return out


def register(app: typer.Typer) -> None:
    """Add ``hpinn predict`` to ``app``."""
    app.command("predict", help="Predict every sample of a dataset; write a Parquet table.")(
        predict_command
    )
