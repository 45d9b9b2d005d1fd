"""The robot DeLaN behind ``hpinn train --model delan`` and ``hpinn evaluate`` (`hpinn.robot`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

__all__ = ["evaluate_robot_checkpoint", "train_robot"]


def train_robot(
    *, data: Path, out: Path, epochs: int, seed: int, batch_size: int, lr: float,
    weight_decay: float, patience: int, validation_fraction: float, test_fraction: float,
    test_split: str, time_limit: float | None, hidden: int | None, threads: int | None,
    name: str | None, version: str,
) -> None:  # fmt: skip
    """Train a robot DeLaN on a robot table; print the split, tau_mse and the checkpoint."""
    from rich.console import Console

    from hpinn.robot import RobotDataError, RobotTrainConfig, fit_robot, load_robot_dataset

    console = Console(stderr=True)
    if test_split == "recorded":
        raise typer.BadParameter("robot tables record no split: use 'auto' or 'none'",
                                 param_hint="--test-split")  # fmt: skip
    try:
        dataset = load_robot_dataset(data)
        config = RobotTrainConfig(
            epochs=epochs, seed=seed, batch_size=batch_size, learning_rate=lr,
            weight_decay=weight_decay, patience=patience,
            validation_fraction=validation_fraction, test_fraction=test_fraction,
            test_split=test_split,  # type: ignore[arg-type]
            time_limit_s=time_limit, threads=threads, name=name or "robot-delan",
            version=version, hidden=64 if hidden is None else hidden,
        )  # fmt: skip
    except RobotDataError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from exc
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    console.print(
        f"[bold]hpinn train[/] delan on {data}: {dataset.n_dof} joints, {dataset.n_samples} "
        f"samples, {len(dataset.trajectory_ids)} trajectories"
    )
    result = fit_robot(config, dataset, out)
    if result.test_trajectories:
        console.print(
            f"test split: {len(result.test_trajectories)} of {len(dataset.trajectory_ids)} "
            f"trajectories (--test-fraction {test_fraction}, drawn with --seed {seed}) held "
            f"out: {', '.join(result.test_trajectories[:20])}"
        )
    else:
        console.print("test split: none (fewer than 3 trajectories or --test-split none)")
    why = "stopped early" if result.stopped_early else (
        "time limit" if result.timed_out else "epoch cap")  # fmt: skip
    console.print(f"checkpoint: {result.checkpoint_path} (best epoch {result.best_epoch}, "
                  f"{result.epochs_run} epochs, {why}, {result.elapsed_s:.1f} s)")  # fmt: skip
    if result.still_improving:
        console.print(
            f"[yellow]warning:[/] stopped by the {why} while the validation tau_mse was still "
            f"improving (best epoch {result.best_epoch}): more epochs or time would help"
        )
    for split, m in result.metrics.items():
        console.print(f"{split}: tau_mse={m['tau_mse']:.4g} (relative {m['relative']:.3g}, "
                      f"{m['samples']} samples)")  # fmt: skip
    typer.echo(json.dumps({"checkpoint": str(result.checkpoint_path), "epochs": result.epochs_run,
                           "metrics": result.metrics}))  # fmt: skip


def evaluate_robot_checkpoint(
    *, checkpoint: Path, data: Path, out: Path, split: str, manifest: Any
) -> None:
    """tau_mse of a robot DeLaN checkpoint on a robot table; write OUT.json and OUT.md."""
    from hpinn.robot import RobotDataError, evaluate_robot, load_robot_checkpoint
    from hpinn.robot import load_robot_dataset as load

    try:
        dataset = load(data)
    except RobotDataError as exc:
        raise typer.BadParameter(str(exc), param_hint="--data") from exc
    model = load_robot_checkpoint(checkpoint)
    recorded = [t for t in manifest.training.get("split", {}).get("test", [])
                if t in set(dataset.trajectory_ids)]  # fmt: skip
    if split == "test" and recorded and manifest.data_fingerprint == dataset.fingerprint:
        part, used = dataset.subset(recorded), "test"
    elif split == "train" and recorded and manifest.data_fingerprint == dataset.fingerprint:
        rest = [t for t in dataset.trajectory_ids if t not in set(recorded)]
        part, used = dataset.subset(rest), "train"
    else:
        part, used = dataset, "all"
    result = evaluate_robot(model, part)
    label = f"{manifest.kind} {manifest.name} v{manifest.version}"
    doc = {"checkpoint": str(checkpoint), "data": str(data), "split": used, "model": label,
           **result.to_dict()}  # fmt: skip
    stem = out.with_suffix("") if out.suffix else out
    stem.parent.mkdir(parents=True, exist_ok=True)
    json_path, md_path = stem.with_suffix(".json"), stem.with_suffix(".md")
    json_path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    joints = " ".join(f"{v:.4g}" for v in result.tau_mse_per_joint)
    md = (f"# Evaluation of {manifest.name}\n\nsplit: {used}, {result.samples} samples\n\n"
          "| figure | value |\n|---|---|\n"
          f"| tau_mse (Σ joints, mean over samples) | {result.tau_mse:.6g} |\n"
          f"| per joint | {joints} |\n"
          f"| relative (÷ mean Σ τ²) | {result.relative:.4g} |\n")  # fmt: skip
    md_path.write_text(md, encoding="utf-8")
    typer.echo(md)
    typer.echo(f"wrote {json_path} and {md_path}")
