"""The study's driver: the dataset cache, the training runs, and `run_study`."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from hpinn.checkpoint import read_manifest
from hpinn.data import Dataset, load_dataset, write_dataset
from hpinn.evaluate.metrics import noise_ceiling
from hpinn.models import MODEL_CONFIGS
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate.simulator import SimulationConfig, simulate
from hpinn.study.config import NoiseOptions, StudyConfig, StudyResult
from hpinn.study.plots import write_plots
from hpinn.study.tables import comparison_table, short, study_markdown
from hpinn.train import TrainConfig, fit

__all__ = ["run_study"]


def _tag(noise: float) -> str:
    return f"n{round(noise * 100):02d}"


class _Study:
    def __init__(self, config: StudyConfig, out: Path, log: Callable[[str], None]) -> None:
        self.c = config
        self.out = out
        self.log = log
        self.shovel = load_shovel(config.shovel)
        self.material = load_material(config.material)
        self.datasets: dict[float, Dataset] = {}

    # -- data ---------------------------------------------------------------------------

    def dataset(self, noise: float) -> Dataset:
        if noise in self.datasets:
            return self.datasets[noise]
        path = self.out / "data" / f"{self.c.shovel}-{_tag(noise)}.parquet"
        if path.is_file():
            ds = load_dataset(path)
        else:
            t0 = time.perf_counter()
            result = simulate(
                SimulationConfig(
                    shovel=self.shovel,
                    material=self.material,
                    n_cycles=self.c.n_cycles,
                    duration=self.c.duration,
                    dt=self.c.dt,
                    noise=noise,
                    seed=self.c.data_seed,
                    test_fraction=self.c.test_fraction,
                )
            )
            write_dataset(result.dataset, path)
            ds = load_dataset(path)
            self.log(
                f"simulated {path.name}: {ds.n_cycles} cycles in "
                f"{time.perf_counter() - t0:.1f} s ({result.resamples} resamples)"
            )
        self.datasets[noise] = ds
        return ds

    # -- training -----------------------------------------------------------------------

    def full_train_cycles(self, ds: Dataset) -> int:
        return len(ds.meta.split.train) if ds.meta.split is not None else ds.n_cycles

    def run(self, kind: str, noise: float, n_train: int | None = None) -> dict[str, Any]:
        """Train (or reuse) one run; return its summary (test report, timings)."""
        ds = self.dataset(noise)
        full = self.full_train_cycles(ds)
        size = None if n_train is None or n_train >= full else n_train
        name = f"{kind}-{_tag(noise)}" + ("" if size is None else f"-c{size}")
        run_dir = self.out / "runs" / name
        ckpt = run_dir / "checkpoint"
        summary_file = run_dir / "summary.json"
        smoothing = {"motion_smoothing": self.c.motion_smoothing}
        level = self.c.options_at(noise) if kind == "hpinn" and size is None else None
        own = {} if level is None else level.hpinn
        options = {"hpinn": {**smoothing, **self.c.hpinn, **own}, "lstm": dict(self.c.lstm),
                   "analytical": {**smoothing, **self.c.analytical}}[kind]  # fmt: skip
        model_cfg = MODEL_CONFIGS[kind].from_dict(options)
        base_epochs = self.c.hpinn_epochs if kind == "hpinn" else self.c.lstm_epochs
        factor = 1.0 if size is None else min(self.c.small_epochs_factor, full / size)
        config = TrainConfig(
            model_kind=kind,
            model=model_cfg,
            epochs=max(1, round(base_epochs * factor)),
            batch_size=self.c.batch_size,
            learning_rate=self.c.learning_rate,
            lr_schedule=self.c.lr_schedule,  # type: ignore[arg-type]
            seed=self.c.train_seed,
            patience=self.c.patience,
            max_train_cycles=size,
            threads=self.c.threads,
            name=f"{self.c.shovel}-{kind}",
        )
        if level is not None:
            config = _with_level(config, level)
        if summary_file.is_file() and (ckpt / "manifest.json").is_file():
            summary: dict[str, Any] = json.loads(summary_file.read_text())
            manifest = read_manifest(ckpt)
            if (
                manifest.data_fingerprint == ds.fingerprint
                and manifest.architecture == model_cfg.to_dict()
                and _same_training(manifest.training.get("hyperparameters", {}), config)
            ):
                return summary
            # a finished run made with other options: retrain it from scratch (its resume
            # state belongs to the old options; an interrupted run's is left to fit to check)
            shutil.rmtree(run_dir / "state", ignore_errors=True)
            summary_file.unlink()
            self.log(f"retraining {name}: its data or options changed")
        t0 = time.perf_counter()
        result = fit(config, ds, run_dir, resume=True)
        epoch_times = [h["epoch_s"] for h in result.history if h.get("epoch", 0) > 0]
        summary = {
            "kind": kind,
            "noise": noise,
            "train_cycles": size if size is not None else full,
            "epochs_run": result.epochs_run,
            "best_epoch": result.best_epoch,
            "stopped_early": result.stopped_early,
            "train_s": result.elapsed_s,
            "epoch_s_median": sorted(epoch_times)[len(epoch_times) // 2] if epoch_times else 0.0,
            "test": result.metrics.get("test"),
            "checkpoint": str(ckpt.relative_to(self.out)),
        }
        summary_file.write_text(json.dumps(summary, indent=1) + "\n")
        self.log(
            f"trained {name}: {result.epochs_run} epochs in {time.perf_counter() - t0:.0f} s; "
            + short(summary["test"])
        )
        return summary


_LEVEL_FIELDS = ("epochs", "batch_size", "lr_schedule", "patience", "weight_average_epochs")
"""The `TrainConfig` fields a `NoiseOptions` can set: a cached run is reused only when its
manifest's are the same."""


def _with_level(config: TrainConfig, level: NoiseOptions) -> TrainConfig:
    """``config`` with the training options of a noise level (`NoiseOptions`) over it."""
    changes: dict[str, Any] = {
        name: getattr(level, name)
        for name in ("epochs", "batch_size", "lr_schedule", "patience")
        if getattr(level, name) is not None
    }
    return dataclasses.replace(config, weight_average_epochs=level.weight_average_epochs, **changes)


def _same_training(recorded: dict[str, Any], config: TrainConfig) -> bool:
    """Whether a cached run's hyper-parameters match ``config`` on `_LEVEL_FIELDS` (a field
    missing from an older manifest counts as its default)."""
    wanted = config.to_dict()
    defaults = TrainConfig().to_dict()
    for name in _LEVEL_FIELDS:
        default = defaults.get(name, 0.0)
        if recorded.get(name, default) != wanted.get(name, default):
            return False
    return True


def run_study(
    config: StudyConfig, out: str | Path, *, log: Callable[[str], None] | None = None
) -> StudyResult:
    """Run the whole study into ``out`` (see the module docstring); return its figures."""
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    say = log or (lambda _msg: None)
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    study = _Study(config, out_dir, say)
    t0 = time.perf_counter()
    elapsed = 0.0
    noise_levels: Sequence[float] = config.noise_levels
    if config.comparison_noise not in noise_levels:
        noise_levels = (*noise_levels, config.comparison_noise)

    noise_runs = {noise: study.run("hpinn", noise) for noise in noise_levels}
    ceilings = {noise: noise_ceiling(study.dataset(noise)) for noise in noise_levels}
    comp = {
        "analytical": study.run("analytical", config.comparison_noise),
        "lstm": study.run("lstm", config.comparison_noise),
        "hpinn": noise_runs[config.comparison_noise],
    }
    full = study.full_train_cycles(study.dataset(config.comparison_noise))
    curve: dict[str, list[dict[str, Any]]] = {"lstm": [], "hpinn": []}
    for n in sorted(set(config.sample_sizes)):
        if n > full:
            continue
        for kind in ("lstm", "hpinn"):
            curve[kind].append(
                comp[kind] if n == full else study.run(kind, config.comparison_noise, n)
            )
    files = write_plots(
        out_dir, study.dataset, noise_runs, curve, comparison_noise=config.comparison_noise
    )

    table_lines, ratios = comparison_table(config, comp)
    timing = {
        kind: {"epoch_s_median": comp[kind]["epoch_s_median"], "train_s": comp[kind]["train_s"],
               "epochs_run": comp[kind]["epochs_run"], "train_cycles": comp[kind]["train_cycles"]}
        for kind in ("lstm", "hpinn")
    }  # fmt: skip
    elapsed = time.perf_counter() - t0
    figures: dict[str, Any] = {
        "config": config.to_dict(),
        "noise_study": {f"{k:.2f}": v for k, v in noise_runs.items()},
        "noise_ceiling_r2": {f"{k:.2f}": v for k, v in ceilings.items()},
        "comparison": comp,
        "ratios": ratios,
        "sample_efficiency": curve,
        "timing": timing,
        "elapsed_s": elapsed,
        "threads": torch.get_num_threads(),
    }
    (out_dir / "study.json").write_text(json.dumps(figures, indent=1) + "\n")
    md = study_markdown(
        config,
        noise_runs=noise_runs,
        ceilings=ceilings,
        comparison_lines=table_lines,
        curve=curve,
        timing=timing,
        elapsed_s=elapsed,
        threads=torch.get_num_threads(),
        plots=files,
    )
    (out_dir / "README.md").write_text(md)
    say(f"study done in {elapsed:.0f} s -> {out_dir / 'README.md'}")
    return StudyResult(
        out=out_dir, figures=figures, files=(out_dir / "study.json", out_dir / "README.md", *files)
    )
