"""`hpinn train`: train a load model on a dataset file and write its checkpoint."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Annotated, Any, Literal

import typer

from hpinn.names import LrSchedule, Selection, TestSplit

TrainKind = Literal["hpinn", "lstm", "analytical", "delan"]
"""``hpinn train --model``: `hpinn.names.TRAINABLE_KINDS` plus ``delan``, the generic n-joint
DeLaN on a robot table (`hpinn.robot`)."""


__all__ = ["register", "train_command"]


def _model_config(kind: str, given: dict[str, Any]) -> Any:
    """The model's config dataclass with the options given on the command line (``given``:
    the config field of each model option, None where the option was not given)."""
    from hpinn.models import MODEL_CONFIGS  # torch: not at import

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
            "and crowd_force columns; for --model delan a robot table with trajectory_id, "
            "q_<i>, qd_<i>, qdd_<i>, tau_<i>. Its recorded train/test split is honoured.",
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
        TrainKind,
        typer.Option(
            "--model",
            help="Model kind: the HPINN, the LSTM or analytical baseline, or delan (the "
            "generic DeLaN of an n-joint robot, trained on its inverse dynamics).",
        ),
    ] = "hpinn",
    epochs: Annotated[int, typer.Option(help="Most epochs (early stopping may end sooner).")] = 200,
    seed: Annotated[int, typer.Option(help="Seed of the weights and every shuffle.")] = 0,
    batch_size: Annotated[
        int | None,
        typer.Option(help="Cycles per optimiser step (default 32; --model delan: samples, 256)."),
    ] = None,
    lr: Annotated[float, typer.Option(help="Adam learning rate (paper: 1e-3).")] = 1e-3,
    lr_schedule: Annotated[
        LrSchedule,
        typer.Option(
            help="'constant' (paper), 'cosine' decay to --min-lr-fraction of --lr, or "
            "'step': --lr, then --min-lr-fraction of it for the last --lr-step-epochs."
        ),
    ] = "constant",
    min_lr_fraction: Annotated[
        float, typer.Option(help="Final fraction of --lr of the cosine and step schedules.")
    ] = 0.05,
    lr_step_epochs: Annotated[
        int, typer.Option(help="--lr-schedule step: the last epochs at the low rate.")
    ] = 10,
    patience: Annotated[
        int, typer.Option(help="Stop after this many epochs without a better validation score.")
    ] = 20,
    min_epochs: Annotated[
        int, typer.Option(help="Never stop early before this many epochs (0: no floor).")
    ] = 0,
    selection: Annotated[
        Selection,
        typer.Option(
            help="What the validation score (early stopping, the saved checkpoint) compares "
            "with the measured motor forces: 'motor' (the predicted forces) or 'sensed' (what "
            "the model's sensors read: with --sensor-lag, its learned lag of the predicted "
            "forces; the same as 'motor' without it). 'motor' with --sensor-lag favours "
            "epochs whose learned lag is too small (docs/model.md, 'Model selection')."
        ),
    ] = "motor",
    selection_smoothing: Annotated[
        float,
        typer.Option(
            help="Window (s) of a moving average of each cycle's force error before the "
            "validation score (0: off): averages the per-sample measurement noise out of the "
            "score, keeps the model's smooth error (docs/model.md, 'Model selection')."
        ),
    ] = 0.0,
    validation_fraction: Annotated[
        float, typer.Option(help="Share of the training cycles held out for early stopping.")
    ] = 0.1,
    test_split: Annotated[
        TestSplit,
        typer.Option(
            help="Test cycles: 'auto' (the file's recorded split; a file without one loses "
            "--test-fraction of its cycles, drawn with --seed, and the run lists them), "
            "'recorded' (error without a recorded split) or 'none' (train on every cycle; no "
            "test metrics). --model delan: 'auto' or 'none' (of the trajectories)."
        ),
    ] = "auto",
    test_fraction: Annotated[
        float,
        typer.Option(help="Share of the cycles held out as the test set when none is recorded."),
    ] = 0.2,
    time_limit: Annotated[
        float | None,
        typer.Option(help="--model delan: stop after this many seconds (best weights kept)."),
    ] = None,
    max_train_cycles: Annotated[
        int | None, typer.Option(help="Train on a seeded subset of this many training cycles.")
    ] = None,
    weight_decay: Annotated[float, typer.Option(help="Adam weight decay (L2).")] = 0.0,
    grad_clip: Annotated[
        float, typer.Option(help="Clip the gradient norm to this; 0 disables clipping.")
    ] = 1.0,
    weight_average_epochs: Annotated[
        float,
        typer.Option(
            help="Validate, early-stop on and save an exponential moving average of the "
            "weights with this time constant in epochs (0: off, the last step's weights). "
            "Takes the mini-batch gradient noise of heavily noisy targets out of the "
            "checkpoint (docs/model.md, 'Weight averaging')."
        ),
    ] = 0.0,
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
    drive_friction: Annotated[
        bool | None,
        typer.Option(
            "--drive-friction/--no-drive-friction",
            help="HPINN: learn a friction law per drive, tanh(v/v_s)(F_c + mu|F|) + b v, "
            "added to the predicted motor forces (default: off, as the shipped checkpoint).",
            show_default=False,
        ),
    ] = None,
    sensor_lag: Annotated[
        bool | None,
        typer.Option(
            "--sensor-lag/--no-sensor-lag",
            help="HPINN: learn a first-order lag tau per drive of the measured motor forces "
            "(the loss compares the lagged predictions; predictions stay un-lagged; "
            "default: off).",
            show_default=False,
        ),
    ] = None,
    identify: Annotated[
        bool,
        typer.Option(
            "--identify",
            help="Identify the handle and dipper masses and the sheave from the training "
            "cycles' samples out of the pile and train on that shovel (the checkpoint keeps "
            "both; see `hpinn identify`).",
        ),
    ] = False,
    normal_inputs: Annotated[
        str | None,
        typer.Option(
            "--normal-inputs",
            help="HPINN: what the F_n network reads: 'motion' (psi, r, their derivatives and "
            "the depth; default, as the shipped checkpoint) or 'cut' (without psi and r: "
            "keeps the per-cycle offset of noisy positions out of F_n: +0.06 to +0.14 F_n R2 "
            "at 25 % noise, docs/results.md).",
        ),
    ] = None,
    loaded_mass_prior: Annotated[
        float | None,
        typer.Option(
            "--loaded-mass-prior",
            help="HPINN: weight of a prior pulling the learned loaded mass towards the "
            "swept-volume mass of the nominal material (0: off, the default; docs/model.md, "
            "'Loaded-mass prior'). With --normal-inputs cut it keeps the loaded mass from "
            "trading with F_n under heavy noise (docs/results.md, '25 % noise').",
        ),
    ] = None,
    loaded_mass_prior_efficiency: Annotated[
        float | None,
        typer.Option(
            "--loaded-mass-prior-efficiency",
            help="HPINN: with --loaded-mass-prior, the share (0, 1] of the swept material the "
            "prior assumes stays in the dipper (the fill efficiency; 1, the default: all of "
            "it; docs/model.md, 'Loaded-mass prior').",
        ),
    ] = None,
    friction_viscous: Annotated[
        bool | None,
        typer.Option(
            "--friction-viscous/--no-friction-viscous",
            help="HPINN: with --drive-friction, learn the viscous part b v of the friction "
            "law (default: on); --no-friction-viscous keeps tanh(v/v_s)(F_c + mu|F|) only.",
            show_default=False,
        ),
    ] = None,
    normal_form: Annotated[
        str | None,
        typer.Option(
            "--normal-form",
            help="HPINN: the form of F_n: 'ratio' (F_t k(history), the default), 'scaled' or "
            "'ratio+bearing' (a cutting part F_t k0 plus a bearing part that does not scale "
            "with F_t; docs/model.md, 'Cutting part plus bearing part').",
        ),
    ] = None,
    friction_speed: Annotated[
        float | None,
        typer.Option(
            "--friction-speed",
            help="HPINN: with --drive-friction, v_s (m/s) of the friction's smooth sign "
            "tanh(v/v_s) (default 0.02).",
        ),
    ] = None,
    out_of_pile_weight: Annotated[
        float | None,
        typer.Option(
            "--out-of-pile-weight",
            help="HPINN: weight of the samples out of the pile (d = 0) in the Lagrangian loss "
            "(default 1; the field recipe: 10).",
        ),
    ] = None,
    tangential_correction: Annotated[
        float | None,
        typer.Option(
            "--tangential-correction",
            help="HPINN: bound b in [0, 1) of a learned correction (1 + b tanh z) of the McKyes "
            "F_t (0, the default: off; the field recipe: 0.5).",
        ),
    ] = None,
    identify_drive_friction: Annotated[
        bool,
        typer.Option(
            "--identify-drive-friction",
            help="With --identify / --identify-material: fit a friction law per drive, "
            "tanh(v/v_s)(F_c + mu|F|) + b v, with the masses and the sheave (data whose "
            "drives carry friction: without it the rigid-body fit is physically inconsistent; "
            "docs/model.md, 'Identifiability of the rigid body').",
        ),
    ] = False,
    identify_sensor_lag: Annotated[
        float,
        typer.Option(
            "--identify-sensor-lag",
            help="With --identify / --identify-material: the time constant (s) of a "
            "first-order lag of the measured forces, modelled in the identification (the "
            "sensor's, given, not fitted; 0: none).",
        ),
    ] = 0.0,
    identify_material: Annotated[
        bool,
        typer.Option(
            "--identify-material",
            help="With --identify's shovel, also identify the material's density, cohesion "
            "and internal friction from the training cycles' samples in the pile and train on "
            "that material (implies --identify; see `hpinn identify --material`).",
        ),
    ] = False,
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
    from hpinn.train import IdentificationWarning, TrainConfig, fit
    from hpinn.train.config import Progress as EpochProgress

    if model == "delan":
        from hpinn.cli._robot import train_robot

        given = {"--alpha": alpha, "--eta": eta, "--regulariser": regulariser,
                 "--supervised": supervised, "--motion-smoothing": motion_smoothing,
                 "--max-train-cycles": max_train_cycles, "--drive-friction": drive_friction,
                 "--sensor-lag": sensor_lag, "--identify": identify or None,
                 "--normal-inputs": normal_inputs, "--loaded-mass-prior": loaded_mass_prior,
                 "--loaded-mass-prior-efficiency": loaded_mass_prior_efficiency,
                 "--friction-viscous": friction_viscous, "--normal-form": normal_form,
                 "--friction-speed": friction_speed, "--out-of-pile-weight": out_of_pile_weight,
                 "--tangential-correction": tangential_correction,
                 "--weight-average-epochs": weight_average_epochs or None,
                 "--identify-material": identify_material or None,
                 "--identify-drive-friction": identify_drive_friction or None,
                 "--identify-sensor-lag": identify_sensor_lag or None,
                 "--selection": None if selection == "motor" else selection,
                 "--min-lr-fraction": None if min_lr_fraction == 0.05 else min_lr_fraction,
                 "--lr-step-epochs": None if lr_step_epochs == 10 else lr_step_epochs,
                 "--selection-smoothing": selection_smoothing or None,
                 "--min-epochs": min_epochs or None}  # fmt: skip
        for option, value in given.items():
            if value is not None:
                raise typer.BadParameter(f"{option} does not apply to --model delan",
                                         param_hint=option)  # fmt: skip
        train_robot(data=data, out=out, epochs=epochs, seed=seed,
                    batch_size=256 if batch_size is None else batch_size, lr=lr,
                    weight_decay=weight_decay, patience=patience,
                    validation_fraction=validation_fraction, test_fraction=test_fraction,
                    test_split=test_split, time_limit=time_limit, hidden=hidden,
                    threads=threads, name=name, version=version)  # fmt: skip
        return
    if time_limit is not None:
        raise typer.BadParameter("applies to --model delan only", param_hint="--time-limit")
    console = Console(stderr=True)
    identification = None
    if identify_drive_friction or identify_sensor_lag:
        from hpinn.physics.identify import IdentificationConfig

        if not (identify or identify_material):
            option = "--identify-drive-friction" if identify_drive_friction else (
                "--identify-sensor-lag")  # fmt: skip
            raise typer.BadParameter("applies with --identify or --identify-material",
                                     param_hint=option)  # fmt: skip
        try:
            identification = IdentificationConfig(drive_friction=identify_drive_friction,
                                                  sensor_lag=identify_sensor_lag)  # fmt: skip
        except ValueError as exc:
            raise typer.BadParameter(str(exc), param_hint="--identify-sensor-lag") from exc
    model_options = {
        "hidden": hidden, "alpha": alpha, "eta": eta, "regulariser": regulariser,
        "supervised": supervised, "motion_smoothing": motion_smoothing,
        "drive_friction": drive_friction, "sensor_lag": sensor_lag,
        "normal_inputs": normal_inputs, "normal_form": normal_form,
        "loaded_mass_prior": loaded_mass_prior,
        "loaded_mass_prior_efficiency": loaded_mass_prior_efficiency,
        "friction_viscous": friction_viscous, "friction_speed": friction_speed,
        "out_of_pile_weight": out_of_pile_weight,
        "tangential_correction": tangential_correction,
    }  # fmt: skip
    try:
        config = TrainConfig(
            model_kind=model,
            model=_model_config(model, model_options),
            epochs=epochs,
            batch_size=32 if batch_size is None else batch_size,
            learning_rate=lr,
            lr_schedule=lr_schedule,
            min_lr_fraction=min_lr_fraction,
            lr_step_epochs=lr_step_epochs,
            weight_decay=weight_decay,
            grad_clip=grad_clip if grad_clip > 0 else None,
            weight_average_epochs=weight_average_epochs,
            seed=seed,
            patience=patience,
            validation_fraction=validation_fraction,
            max_train_cycles=max_train_cycles,
            test_split=test_split,
            test_fraction=test_fraction,
            identify="shovel+material" if identify_material else identify,
            identification=identification,
            selection=selection,
            selection_smoothing=selection_smoothing,
            min_epochs=min_epochs,
            threads=threads,
            name=name,
            version=version,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    dataset = load_dataset(data)
    console.print(f"[bold]hpinn train[/] {model} on {dataset!r}")
    foreign = dataset.meta.foreign_report()
    if foreign is not None:
        console.print(f"[yellow]note:[/] {data}: {foreign}")
    _print_split(console, dataset, config)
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

        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", IdentificationWarning)
            result = fit(config, dataset, out, progress=on_epoch, resume=resume)
        for w in caught:
            if issubclass(w.category, IdentificationWarning):
                console.print(f"[yellow]warning:[/] {w.message}")
            else:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        bar.update(task, completed=bar.tasks[0].total)
    test = result.metrics.get("test")
    if identify or identify_material:
        from hpinn.checkpoint import read_manifest

        record = read_manifest(result.checkpoint_path).training.get("identification", {})
        console.print("identified shovel (trained on it): " + ", ".join(
            f"{k} {v['believed']:.6g} -> {v['value']:.6g}" for k, v in
            record.get("parameters", {}).items()))  # fmt: skip
        if "material" in record:
            console.print("identified material (trained on it): " + ", ".join(
                f"{k} {v['believed']:.6g} -> {v['value']:.6g}"
                + ("" if v["identified"] else " (not identified: believed kept)")
                for k, v in record["material"]["parameters"].items()))  # fmt: skip
    console.print(
        f"checkpoint: {result.checkpoint_path} (best epoch {result.best_epoch}, "
        f"{result.epochs_run} epochs, {'stopped early, ' if result.stopped_early else ''}"
        f"{result.elapsed_s:.1f} s)"
    )
    if result.still_improving:
        console.print(
            f"[yellow]warning:[/] stopped at the epoch cap ({config.epochs}) while the "
            f"validation score was still improving (best epoch {result.best_epoch}, within "
            f"the last {config.patience}): more epochs would probably help; raise --epochs "
            "and train again (or --resume with more --epochs)"
        )
    if test is not None:
        from hpinn.evaluate.report import EvaluationReport

        console.print(EvaluationReport.from_dict(test).to_markdown("Test metrics"))
    typer.echo(json.dumps({"checkpoint": str(result.checkpoint_path), "epochs": result.epochs_run}))


def _print_split(console: Any, dataset: Any, config: Any) -> None:
    """Say on stderr which cycles are held out as the test set, and why."""
    from hpinn.train import split_cycles
    from hpinn.train.loop import test_split_source

    try:
        source = test_split_source(dataset, config)
        _, _, test_ids = split_cycles(dataset, config)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--test-split") from exc
    shown = ", ".join(test_ids[:20]) + (" ..." if len(test_ids) > 20 else "")
    if source == "none":
        console.print("test split: none (--test-split none): every cycle trains; no test metrics")
    elif source == "recorded":
        console.print(f"test split: the file's recorded split, {len(test_ids)} cycles held out: "
                      f"{shown}")  # fmt: skip
    else:
        console.print(
            f"[yellow]test split:[/] the file records none: {len(test_ids)} of "
            f"{len(dataset.cycle_ids)} cycles (--test-fraction {config.test_fraction}, drawn "
            f"with --seed {config.seed}) are held out and never trained on: {shown} "
            "(--test-split none trains on all)"
        )


def register(app: typer.Typer) -> None:
    """Add ``hpinn train`` to ``app``."""
    app.command("train", help="Train a load model on a dataset and write its checkpoint.")(
        train_command
    )
