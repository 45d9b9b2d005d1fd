"""`hpinn identify`: the shovel's masses and sheave identified from a dataset's motor forces.

    hpinn identify --data FILE [--shovel FILE_OR_NAME] [--out shovel.toml]
                   [--drive-friction] [--sensor-lag TAU]

Uses the samples out of the pile (depth 0: no resistance, the motor forces are the rigid-body
dynamics alone; `hpinn.physics.identify`). The believed shovel is the file's metadata (or
``--shovel``); its lengths and g are kept, its handle and dipper masses and sheave are fitted.
Prints believed against identified with standard errors, warns on stderr where a number
differs by more than ``--warn-above`` (masses, relative) or ``--warn-sheave`` (a fraction of
the reach L_b + L_d) or where the data does not identify it, and writes the identified shovel
as TOML or JSON with ``--out``. ``--drive-friction`` fits a friction law per drive with them
(printed) and ``--sensor-lag TAU`` models a known first-order lag of the measured forces, as
``hpinn train --identify-drive-friction / --identify-sensor-lag`` do.

    hpinn identify --data FILE --material [--material-out material.toml]

then identifies the material's density, cohesion and internal friction from the samples IN the
pile with the identified shovel (`hpinn.physics.identify_material`; F_n left free), against the
file's material; external friction and cutting angle are held (flagged).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["identify_command", "register", "shovel_file_text"]


def shovel_file_text(values: dict[str, Any], suffix: str) -> str:
    """A shovel configuration file (``ShovelConfig.to_dict()``) as TOML (``.toml``) or JSON."""
    if suffix == ".json":
        return json.dumps(values, indent=2) + "\n"
    if suffix != ".toml":
        raise typer.BadParameter(f"write .toml or .json, not {suffix!r}", param_hint="--out")
    lines = []
    for key, value in values.items():
        text = json.dumps(value) if isinstance(value, str) else repr(float(value))
        lines.append(f"{key} = {text}")
    return "\n".join(lines) + "\n"


def identify_command(
    data: Annotated[
        Path, typer.Option("--data", help="Dataset with motor forces.", exists=True, dir_okay=False)
    ],
    out: Annotated[
        Path | None, typer.Option("--out", help="Write the identified shovel (.toml or .json).")
    ] = None,
    shovel: Annotated[
        str | None,
        typer.Option(help="Believed shovel: a shipped name or a file (default: the data's)."),
    ] = None,
    cycles: Annotated[
        str, typer.Option(help="Cycles used: 'train' (the recorded split's), 'all'.")
    ] = "all",
    warn_above: Annotated[
        float, typer.Option(help="Warn where an identified mass differs by more than this.")
    ] = 0.03,
    warn_sheave: Annotated[
        float,
        typer.Option(help="Warn where the sheave moved by more than this fraction of the reach."),
    ] = 0.01,
    motion_smoothing: Annotated[
        float, typer.Option(help="Window (s) of the motion fusion (0: off).")
    ] = 2.0,
    drive_friction: Annotated[
        bool,
        typer.Option(
            "--drive-friction",
            help="Also fit a friction law per drive, tanh(v/v_s)(F_c + mu|F|) + b v, with the "
            "masses and the sheave (data whose drives carry friction: without it the rigid-body "
            "fit is physically inconsistent; docs/model.md, 'Identifiability of the rigid body').",
        ),
    ] = False,
    sensor_lag: Annotated[
        float,
        typer.Option(
            "--sensor-lag",
            help="The time constant (s) of a first-order lag of the measured forces, modelled "
            "in the regression (the sensor's, given, not fitted; 0: none).",
        ),
    ] = 0.0,
    material: Annotated[
        bool,
        typer.Option(
            "--material",
            help="Then identify the material's density, cohesion and internal friction from "
            "the samples in the pile with the identified shovel (the data's material is the "
            "believed one; --material-out writes it).",
        ),
    ] = False,
    material_out: Annotated[
        Path | None,
        typer.Option("--material-out", help="Write the identified material (.toml or .json)."),
    ] = None,
) -> None:
    """Identify the handle and dipper masses and the sheave from the samples out of the pile."""
    import torch

    from hpinn.data import load_dataset
    from hpinn.physics.config import ConfigError, load_shovel
    from hpinn.physics.identify import IdentificationConfig, IdentificationError, identify_shovel

    dataset = load_dataset(data)
    try:
        believed = dataset.meta.shovel if shovel is None else load_shovel(shovel)
    except ConfigError as exc:
        raise typer.BadParameter(str(exc), param_hint="--shovel") from exc
    if cycles not in ("all", "train"):
        raise typer.BadParameter("give 'all' or 'train'", param_hint="--cycles")
    ids = None
    if cycles == "train":
        if dataset.split is None:
            raise typer.BadParameter(f"{data} records no split; use --cycles all",
                                     param_hint="--cycles")  # fmt: skip
        ids = dataset.split.train
    if not dataset.has_forces:
        raise typer.BadParameter(f"{data} has no hoist_force/crowd_force columns",
                                 param_hint="--data")  # fmt: skip
    try:
        settings = IdentificationConfig(
            motion_smoothing=motion_smoothing, drive_friction=drive_friction, sensor_lag=sensor_lag
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--sensor-lag") from exc
    try:
        result = identify_shovel(dataset.to_batch(ids, dtype=torch.float64), believed, settings)
    except IdentificationError as exc:
        typer.echo(f"error: {data}: {exc}", err=True)
        raise typer.Exit(1) from exc
    reach = believed.handle_length + believed.dipper_length
    typer.echo(f"identification of {believed.name!r} from {data} "
               f"({result.empty_samples} empty-dipper and {result.loaded_samples} loaded samples "
               f"out of the pile)")  # fmt: skip
    typer.echo(f"{'parameter':<12} {'believed':>12} {'identified':>12} {'std. error':>11}")
    for p in result.parameters:
        err = "-" if p.standard_error == float("inf") else f"{p.standard_error:.4g}"
        flag = "" if p.identified else "  (not identified: believed kept)"
        typer.echo(f"{p.name:<12} {p.believed:>12.6g} {p.value:>12.6g} {err:>11}{flag}")
        sheave = p.name.startswith("sheave")
        scale = reach if sheave else abs(p.believed)
        if (
            p.identified
            and abs(p.value - p.believed) > (warn_sheave if sheave else warn_above) * scale
        ):
            typer.echo(f"warning: {p.name} identified {p.value:.6g}, believed {p.believed:.6g} "
                       f"({(p.value - p.believed) / scale:+.1%}"
                       f"{' of the reach' if p.name.startswith('sheave') else ''}): the file's "
                       "shovel does not fit its own motor forces", err=True)  # fmt: skip
    typer.echo(f"residual RMS: hoist {result.residual_rms[0] / 1e3:.4g} kN, crowd "
               f"{result.residual_rms[1] / 1e3:.4g} kN (relative {result.relative_residual:.3g}); "
               f"condition number {result.condition_number:.3g}")  # fmt: skip
    if result.friction is not None:
        f = result.friction
        for i, drive in enumerate(("hoist", "crowd")):
            typer.echo(
                f"{drive} friction: F_c {f.coulomb[i]:.4g} N (± {f.standard_errors[0][i]:.3g}), "
                f"mu {f.load[i]:.4g} (± {f.standard_errors[1][i]:.3g}), b {f.viscous[i]:.4g} "
                f"N·s/m (± {f.standard_errors[2][i]:.3g}); v_s {f.smoothing_speed:g} m/s"
            )
    if result.base is not None:
        b = result.base
        typer.echo(
            f"base parameters (no lengths): π1 {b.values[0]:.6g} kg, π2 {b.values[1]:.6g} kg·m, "
            f"π3 {b.values[2]:.6g} kg·m² (± {b.standard_errors[2]:.3g}; from the identified "
            f"masses and the believed lengths {b.pi3_from_lengths:.6g})"
        )
    for problem in result.problems:
        typer.echo(f"warning: {problem}", err=True)
    if out is not None:
        out.write_text(shovel_file_text(result.shovel.to_dict(), out.suffix.lower()),
                       encoding="utf-8")  # fmt: skip
        typer.echo(f"wrote {out}")
    if material or material_out is not None:
        _identify_material(dataset.to_batch(ids, dtype=torch.float64), result.shovel,
                           dataset.meta.material, motion_smoothing, warn_above, material_out,
                           data)  # fmt: skip


_ANGLES = ("internal_friction", "external_friction", "cutting_angle")


def _identify_material(batch: Any, shovel: Any, believed: Any, motion_smoothing: float,
                       warn_above: float, out: Path | None, data: Path) -> None:  # fmt: skip
    """`hpinn identify --material`: believed against identified material (angles in degrees)."""
    import math

    from hpinn.physics.identify import IdentificationError
    from hpinn.physics.identify_material import MaterialIdentificationConfig, identify_material

    try:
        result = identify_material(
            batch, shovel, believed, MaterialIdentificationConfig(motion_smoothing=motion_smoothing)
        )
    except IdentificationError as exc:  # fmt: skip
        typer.echo(f"error: {data}: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(f"material identification of {believed.name!r} with the identified shovel "
               f"({result.pile_samples} samples in the pile, {result.loaded_samples} loaded "
               "out of it)")  # fmt: skip
    typer.echo(f"{'parameter':<22} {'believed':>10} {'identified':>11} {'std. error':>11}")
    for p in result.parameters:
        deg = p.name in _ANGLES
        k = 180.0 / math.pi if deg else 1.0
        name = p.name + ("_deg" if deg else "")
        err = "-" if not math.isfinite(p.standard_error) else f"{p.standard_error * k:.4g}"
        flag = "" if p.identified else "  (not identified: believed kept)"
        typer.echo(f"{name:<22} {p.believed * k:>10.6g} {p.value * k:>11.6g} {err:>11}{flag}")
        if p.identified and abs(p.value - p.believed) > warn_above * abs(p.believed):
            typer.echo(f"warning: {p.name} identified {p.value * k:.6g}, believed "
                       f"{p.believed * k:.6g} ({p.value / p.believed - 1:+.1%}): the file's "
                       "material does not fit its own motor forces", err=True)  # fmt: skip
    typer.echo(
        f"residual RMS {result.residual_rms / 1e3:.4g} kN (relative "
        f"{result.relative_residual:.3g}, F_n projected out); condition number "
        f"{result.condition_number:.3g}; correlation(γ, c) {result.correlation:+.2f}"
    )
    for problem in result.problems:  # fmt: skip
        typer.echo(f"warning: {problem}", err=True)
    if out is not None:
        out.write_text(shovel_file_text(result.material.to_dict(), out.suffix.lower()),
                       encoding="utf-8")  # fmt: skip
        typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    """Add ``hpinn identify`` to ``app``."""
    app.command("identify", help="Identify the shovel's masses and sheave from a dataset.")(
        identify_command
    )
