"""`hpinn calibrate`: fit the latent intervals of a checkpoint on data with the true latents.

    hpinn calibrate --checkpoint DIR --data FILE [--data FILE2 ...] [--level 0.9]

Stores a `hpinn.uncertainty.Calibration` in the checkpoint's manifest (key ``uncertainty``;
the weights are unchanged): from then on `hpinn.inference`, ``hpinn predict``,
``hpinn evaluate`` and the service give 90 % intervals on F_t, F_n and the loaded mass.
The data must carry the true latents, i.e. be simulated (``hpinn simulate``): measured field
data has no latent truth and cannot calibrate. Give one file per case you want covered (the
exact configuration, and the shovel or material you are unsure of, simulated with the values
you believe possible); with several files each file is covered at the level on its own
(``--per-file``, the default), else the samples are pooled. The intervals follow two
sensitivities (`hpinn.uncertainty`): σ, the spread of the latents under the perturbed
configurations of ``--perturbations``, and ρ, the latent shift the window's measured motor
forces point at along the same perturbations; their weights are calibrated here, and a
window without measured forces gets the intervals of a second calibration without ρ
(``--no-residual``: σ only). A third calibration serves whole files (``hpinn predict``,
``hpinn evaluate``: a file is one shovel): ρ fitted over blocks of 40 consecutive cycles,
where a wrong material shows although one window at 10 % noise cannot show it (its own
perturbations, ``each+rigid``; kept only where it narrows an interval; files of at least 40
cycles). Per file, the files are also split into two case types by a statistic of that block
fit (Z, about 1 where the forces are explained as well as the noise allows, larger with a
wrong material): a "quiet" type with narrow intervals and a "biased" one with wide
intervals, each calibrated on its own files, where the files' Z show a gap and every file
has at least 4 blocks (``--one-type``: no split; docs/model.md "Latent intervals"). A
registered model's manifest is part of its identity:
calibrate a checkpoint before registering it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

__all__ = ["calibrate_command", "register"]


def calibrate_command(
    checkpoint: Annotated[
        Path,
        typer.Option(
            "--checkpoint",
            help="Checkpoint directory; its manifest gains the 'uncertainty' key.",
            exists=True,
            file_okay=False,
        ),
    ],
    data: Annotated[
        list[Path],
        typer.Option(
            "--data",
            help="Simulated dataset file(s) with the true latents; one per case (repeat --data).",
            exists=True,
            dir_okay=False,
        ),
    ],
    level: Annotated[float, typer.Option(help="Default nominal level of the intervals.")] = 0.9,
    per_file: Annotated[
        bool,
        typer.Option(
            "--per-file/--pooled",
            help="Cover each file at the level (q̂ the largest "
            "of the files') or pool every sample (marginal).",
        ),
    ] = True,
    perturbations: Annotated[
        str,
        typer.Option(
            help="Perturbation set of the sensitivities: 'pair' (material soft/hard, "
            "2 extra passes per prediction), 'each' (material parameters one at a "
            "time, 6), 'each+rigid' (also one mass and one sheave direction for the "
            "residual fit, 8) or 'each+shovel' (masses and sheave both ways, 10)."
        ),
    ] = "pair",
    residual: Annotated[
        bool,
        typer.Option(
            "--residual/--no-residual",
            help="Let the measured motor forces widen the intervals (the residual "
            "sensitivity, weight calibrated here) or use σ only.",
        ),
    ] = True,
    case_types: Annotated[
        bool,
        typer.Option(
            "--case-types/--one-type",
            help="Per file: split the files into a quiet and a biased case type by the "
            "block residual's statistic Z, each with its own interval scale (where their Z "
            "show a gap; files of >= 160 cycles), or one type whose width follows the block "
            "residual (the second round's method).",
        ),
    ] = True,
    batch_size: Annotated[int, typer.Option(help="Cycles per forward pass.")] = 256,
) -> None:
    """Calibrate the latent intervals of a checkpoint and store them in its manifest."""
    import numpy as np

    from hpinn.checkpoint import load_checkpoint, set_uncertainty
    from hpinn.data import load_dataset
    from hpinn.guards import configuration_differences
    from hpinn.uncertainty import (
        LATENTS,
        PERTURBATION_SETS,
        calibrate,
        concatenate_batches,
        coverage_report,
        dataset_intervals,
    )

    if not 0.0 < level < 1.0:
        raise typer.BadParameter("must be in (0, 1)", param_hint="--level")
    if perturbations not in PERTURBATION_SETS:
        raise typer.BadParameter(f"one of {sorted(PERTURBATION_SETS)}",
                                 param_hint="--perturbations")  # fmt: skip
    loaded = load_checkpoint(checkpoint)
    batches, groups, names = [], [], []
    for path in data:
        ds = load_dataset(path)
        batch = ds.to_batch()
        if any(getattr(batch, name) is None for name in LATENTS):
            raise typer.BadParameter(
                f"{path} has no true latents (tangential_resistance, normal_resistance, "
                "loaded_mass): calibration needs simulated data (`hpinn simulate`); measured "
                "data cannot calibrate the intervals",
                param_hint="--data",
            )
        for message in configuration_differences(
            loaded.manifest.shovel, loaded.manifest.material, ds.meta.shovel, ds.meta.material
        ):
            typer.echo(f"note: {path}: {message} (a perturbed case)", err=True)
        batches.append(batch)
        groups += [str(path)] * batch.batch_size
        names.append({"file": str(path), "fingerprint": ds.fingerprint})
    batch = concatenate_batches(batches)
    cal = calibrate(
        loaded.model,
        batch,
        level=level,
        groups=groups if per_file else None,
        cases=groups,
        perturbations=PERTURBATION_SETS[perturbations],
        info={"data": names, "per_file": per_file, "perturbation_set": perturbations},
        chunk_size=batch_size,
        residual=residual,
        case_types=case_types,
    )
    set_uncertainty(checkpoint, cal.to_dict())
    bare = cal.for_unmeasured()
    report = coverage_report(
        dataset_intervals(loaded.model, batch, cal, chunk_size=batch_size, cases=groups), batch
    )
    typer.echo(
        json.dumps(
            {
                "checkpoint": str(checkpoint),
                "level": level,
                "quantile": {k: cal.q(k) for k in cal.quantiles},
                "floor": dict(cal.floors),
                "normaliser": {k: cal.scale(k)._asdict() for k in cal.quantiles},
                "normaliser_without_forces": {
                    k: {**bare.scale(k)._asdict(), "quantile": bare.q(k)} for k in cal.quantiles
                },
                "calibration_coverage": report,
                "case_gates": None if cal.dataset is None else dict(cal.dataset.gates) or None,
                "cycles": int(batch.batch_size),
            },
            default=lambda x: float(np.asarray(x)),
        )
    )


def register(app: typer.Typer) -> None:
    """Add ``hpinn calibrate`` to ``app``."""
    app.command("calibrate", help="Calibrate a checkpoint's latent intervals on simulated data.")(
        calibrate_command
    )
