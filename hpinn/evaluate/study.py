"""The paper's synthetic study end to end (`hpinn reproduce`): data, training, tables, plots.

Steps (every number is measured on the recorded test split of each dataset):

1. **Noise study** (paper Tables 1–3, Figs. 9–11): simulate the dataset at each noise level
   (WK-55, 1000 cycles, 800/200 split by default), train the HPINN on each, evaluate hoist,
   crowd and the latent F_n against the noisy targets (as the paper) and the clean truth.
2. **Method comparison** (Table 5 style) on the ``comparison_noise`` set (10 %): the
   analytical baseline, the pure LSTM and the HPINN on the same test cycles; RMSE ratios.
3. **Sample efficiency**: LSTM and HPINN trained on 25 … 800 cycles of the comparison set
   (seeded subsets; the validation cycles are carved from them), test R².
4. **Plots** (PNG, matplotlib Agg): predicted vs true hoist / crowd / F_n over one test cycle
   at each noise level, F_n predicted vs truth scatter, the sample-efficiency curve.

Outputs under ``out``: ``data/`` (the datasets), ``runs/<kind>-<tag>/`` (``hpinn.train``
run directories with their checkpoints), ``study.json`` (every figure), ``README.md`` (the
tables, beside the paper's numbers), ``*.png``. The study is restartable: a dataset file or
a finished run (checkpoint with test metrics) already in ``out`` is reused, not redone.
Nothing here looks at the simulator's hidden law; the test cycles are never used for
training or model selection.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from hpinn.evaluate.report import CHANNELS, EvaluationReport, predict_batch

__all__ = ["PAPER_TABLES", "StudyConfig", "StudyResult", "noise_ceiling", "run_study"]

PAPER_TABLES: dict[str, dict[float, tuple[float, float, float]]] = {
    # channel -> noise -> (RMSE, MAE, R²), SI units (N); paper Tables 1-3 (×1e5 N / ×1e3 N)
    "hoist_force": {
        0.00: (0.55e5, 0.46e5, 0.99),
        0.05: (0.78e5, 0.61e5, 0.99),
        0.10: (1.19e5, 0.91e5, 0.97),
        0.15: (1.75e5, 1.36e5, 0.95),
        0.20: (2.61e5, 2.08e5, 0.89),
        0.25: (2.83e5, 2.20e5, 0.88),
    },
    "crowd_force": {
        0.00: (0.47e5, 0.36e5, 0.99),
        0.05: (0.52e5, 0.40e5, 0.99),
        0.10: (0.73e5, 0.59e5, 0.98),
        0.15: (0.86e5, 0.64e5, 0.98),
        0.20: (1.33e5, 1.04e5, 0.96),
        0.25: (1.46e5, 1.11e5, 0.95),
    },
    "normal_resistance": {
        0.00: (17.21e3, 12.08e3, 0.99),
        0.05: (17.31e3, 12.14e3, 0.99),
        0.10: (23.65e3, 19.00e3, 0.99),
        0.15: (29.52e3, 23.89e3, 0.98),
        0.20: (45.24e3, 31.64e3, 0.96),
        0.25: (49.60e3, 35.02e3, 0.94),
    },
}
"""The paper's Tables 1-3 (HPINN on its synthetic WK-55 data), converted to newtons."""

PAPER_TABLE5 = {
    "analytical": (939.69, 700.46, 0.81),
    "lstm": (819.19, 581.99, 0.86),
    "hpinn": (641.04, 504.97, 0.88),
}
"""The paper's Table 5 (field data of the 1:7 prototype, units as printed): RMSE, MAE, R²."""


@dataclass(frozen=True)
class StudyConfig:
    """What the study runs. Defaults are the paper's setting; `quick` is a smoke test.

    Attributes:
        shovel, material: shipped names or config paths (``hpinn.physics.config``).
        n_cycles: cycles per dataset (paper: 1000).
        test_fraction: recorded test share (paper: 200 of 1000).
        duration, dt: cycle duration and sampling interval (s) of the simulator.
        noise_levels: noise amplitudes a (fractions) of the noise study.
        comparison_noise: the noise of the method comparison and sample-efficiency sets.
        sample_sizes: training-cycle counts of the sample-efficiency curve (values above the
            available training cycles are dropped; the largest reuses the full runs).
        data_seed: seed of the simulated datasets.
        train_seed: seed of every training run.
        hpinn_epochs, lstm_epochs: most epochs of a full-size run; patience: early stopping.
        small_epochs_factor: runs on N < full training cycles get up to
            ``min(factor, full/N)`` × the epochs (fewer steps per epoch), still early-stopped.
        batch_size, learning_rate, lr_schedule: as `hpinn.train.TrainConfig`.
        hpinn, lstm, analytical: model config dicts (``{}``: the models' defaults, with
            ``motion_smoothing`` below for the two physics models).
        motion_smoothing: Savitzky–Golay window (s) of the HPINN's and the analytical method's
            motion smoother (``HPINNConfig.motion_smoothing``), the same at every noise level.
        threads: torch threads for the whole study.
    """

    shovel: str = "wk55"
    material: str = "ore"
    n_cycles: int = 1000
    test_fraction: float = 0.2
    duration: float = 12.0
    dt: float = 0.1
    noise_levels: tuple[float, ...] = (0.0, 0.05, 0.10, 0.15, 0.20, 0.25)
    comparison_noise: float = 0.10
    sample_sizes: tuple[int, ...] = (25, 50, 100, 200, 400, 800)
    data_seed: int = 0
    train_seed: int = 0
    hpinn_epochs: int = 200
    lstm_epochs: int = 200
    patience: int = 20
    small_epochs_factor: float = 4.0
    batch_size: int = 32
    learning_rate: float = 1e-3
    lr_schedule: str = "constant"
    hpinn: dict[str, Any] = field(default_factory=dict)
    lstm: dict[str, Any] = field(default_factory=dict)
    analytical: dict[str, Any] = field(default_factory=dict)
    motion_smoothing: float = 2.0
    threads: int | None = None

    @classmethod
    def quick(cls) -> StudyConfig:
        """A smoke-test study: every step and output, tiny data and epochs (< 5 min)."""
        return cls(
            n_cycles=40,
            noise_levels=(0.0, 0.10, 0.25),
            sample_sizes=(10, 32),
            hpinn_epochs=2,
            lstm_epochs=2,
            patience=2,
            small_epochs_factor=1.0,
            batch_size=16,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class StudyResult:
    """The study's figures (also written to ``study.json``) and where the outputs are."""

    out: Path
    figures: dict[str, Any]
    files: tuple[Path, ...]


def _tag(noise: float) -> str:
    return f"n{round(noise * 100):02d}"


class _Study:
    def __init__(self, config: StudyConfig, out: Path, log: Callable[[str], None]) -> None:
        from hpinn.physics.config import load_material, load_shovel

        self.c = config
        self.out = out
        self.log = log
        self.shovel = load_shovel(config.shovel)
        self.material = load_material(config.material)
        self.datasets: dict[float, Any] = {}

    # -- data ---------------------------------------------------------------------------

    def dataset(self, noise: float) -> Any:
        from hpinn.data import load_dataset, write_dataset
        from hpinn.simulate.simulator import SimulationConfig, simulate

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

    def full_train_cycles(self, ds: Any) -> int:
        return len(ds.meta.split.train) if ds.meta.split is not None else ds.n_cycles

    def run(self, kind: str, noise: float, n_train: int | None = None) -> dict[str, Any]:
        """Train (or reuse) one run; return its summary (test report, timings)."""
        from hpinn.checkpoint import read_manifest
        from hpinn.models import AnalyticalConfig, HPINNConfig, LSTMConfig
        from hpinn.train import TrainConfig, fit

        ds = self.dataset(noise)
        full = self.full_train_cycles(ds)
        size = None if n_train is None or n_train >= full else n_train
        name = f"{kind}-{_tag(noise)}" + ("" if size is None else f"-c{size}")
        run_dir = self.out / "runs" / name
        ckpt = run_dir / "checkpoint"
        summary_file = run_dir / "summary.json"
        smoothing = {"motion_smoothing": self.c.motion_smoothing}
        model_cfg: Any
        if kind == "hpinn":
            model_cfg = HPINNConfig.from_dict({**smoothing, **self.c.hpinn})
        elif kind == "lstm":
            model_cfg = LSTMConfig.from_dict(dict(self.c.lstm))
        else:
            model_cfg = AnalyticalConfig.from_dict({**smoothing, **self.c.analytical})
        if summary_file.is_file() and (ckpt / "manifest.json").is_file():
            summary: dict[str, Any] = json.loads(summary_file.read_text())
            manifest = read_manifest(ckpt)
            if (
                manifest.data_fingerprint == ds.fingerprint
                and manifest.architecture == model_cfg.to_dict()
            ):
                return summary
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
            + _short(summary["test"])
        )
        return summary


def _short(test: dict[str, Any] | None) -> str:
    if not test:
        return "no test metrics"
    noisy = test["metrics"].get("noisy", {})
    parts = []
    for ch in ("hoist_force", "crowd_force", "normal_resistance"):
        if ch in noisy and noisy[ch]["r2"] is not None:
            parts.append(f"{ch} R²={noisy[ch]['r2']:.4f}")
    return ", ".join(parts)


def _metric(summary: dict[str, Any], ch: str, target: str = "noisy") -> dict[str, Any] | None:
    test = summary.get("test")
    if not test:
        return None
    got: dict[str, Any] | None = test["metrics"].get(target, {}).get(ch)
    return got


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x / scale:.{digits}f}"


def noise_ceiling(dataset: Any) -> dict[str, float | None]:
    """R² of the *clean truth* against the noisy targets on the test split, per motor force.

    No model can beat it on average against the noisy targets: it is what a perfect
    prediction of the noise-free force scores (paper Eq. 18), set by the noise amplitude and
    by how much each force varies within a cycle.
    """
    from hpinn.evaluate.metrics import channel_metrics

    split = dataset.meta.split
    batch = dataset.to_batch(split.test if split is not None else None)
    if batch.clean_motor_forces is None or batch.motor_forces is None:
        return {}
    out: dict[str, float | None] = {}
    for j, ch in enumerate(("hoist_force", "crowd_force")):
        m = channel_metrics(
            batch.clean_motor_forces[..., j], batch.motor_forces[..., j], batch.mask
        )
        out[ch] = m.r2
    return out


def _noise_tables(
    c: StudyConfig,
    noise_runs: dict[float, dict[str, Any]],
    ceilings: dict[float, dict[str, float | None]],
) -> list[str]:
    lines: list[str] = []
    specs = (
        ("hoist_force", "Table 1: hoist force", 1e5, "10⁵ N"),
        ("crowd_force", "Table 2: crowd force", 1e5, "10⁵ N"),
        ("normal_resistance", "Table 3: normal resistance F_n (latent)", 1e3, "10³ N"),
    )
    for ch, title, scale, unit in specs:
        lines += [
            f"### {title}",
            "",
            f"RMSE and MAE in {unit}. *noisy*: against the noisy targets (the paper's tables); "
            "*clean*: against the noise-free truth. F_n is never noisy. *ceiling*: R² of the "
            "clean truth itself against the noisy targets (no model can beat it on average).",
            "",
            "| noise | RMSE noisy | MAE noisy | R² noisy | ceiling | RMSE clean | MAE clean "
            "| R² clean | paper RMSE | paper MAE | paper R² |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for noise in c.noise_levels:
            s = noise_runs[noise]
            n, cl = _metric(s, ch, "noisy"), _metric(s, ch, "clean")
            paper = PAPER_TABLES[ch].get(round(noise, 2))
            cells = [f"{noise * 100:.0f} %"]
            for m in (n, cl):
                cells += (
                    [_fmt(m["rmse"], scale), _fmt(m["mae"], scale), _fmt(m["r2"], 1, 4)]
                    if m
                    else ["n/a"] * 3
                )
                if m is n:
                    cells.append(_fmt(ceilings.get(noise, {}).get(ch), 1, 4))
            cells += (
                [_fmt(paper[0], scale), _fmt(paper[1], scale), _fmt(paper[2])]
                if paper
                else ["–"] * 3
            )
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _comparison_table(
    c: StudyConfig, comp: dict[str, dict[str, Any]]
) -> tuple[list[str], dict[str, Any]]:
    lines = [
        f"### Table 5 style: methods on the {c.comparison_noise * 100:.0f} % noise test set",
        "",
        "Against the noisy targets (RMSE, MAE in N). The paper's Table 5 is on field data of "
        "the 1:7 prototype (RMSE 939.69 / 819.19 / 641.04, R² 0.81 / 0.86 / 0.88 for "
        "analytical / LSTM / HPINN), so only the ranking and the ratios compare.",
        "",
        "| method | channel | RMSE | MAE | R² | RMSE clean | R² clean |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    ratios: dict[str, Any] = {}
    for kind in ("analytical", "lstm", "hpinn"):
        for ch in ("hoist_force", "crowd_force"):
            m, cl = _metric(comp[kind], ch), _metric(comp[kind], ch, "clean")
            if m is None:
                continue
            lines.append(
                f"| {kind} | {CHANNELS[ch][0]} | {m['rmse']:.4g} | {m['mae']:.4g} | "
                f"{_fmt(m['r2'], 1, 4)} | {cl['rmse'] if cl else float('nan'):.4g} | "
                f"{_fmt(cl['r2'] if cl else None, 1, 4)} |"
            )
    lines.append("")
    lines += [
        "| ratio of RMSE | hoist (noisy) | crowd (noisy) | hoist (clean) | crowd (clean) "
        "| target |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for other, target in (("lstm", 0.75), ("analytical", 0.65)):
        row = []
        for which in ("noisy", "clean"):
            for ch in ("hoist_force", "crowd_force"):
                h, o = _metric(comp["hpinn"], ch, which), _metric(comp[other], ch, which)
                r = h["rmse"] / o["rmse"] if h and o and o["rmse"] > 0 else float("nan")
                suffix = "" if which == "noisy" else "_clean"
                ratios[f"hpinn_over_{other}_{ch}{suffix}"] = r
                row.append(f"{r:.3f}")
        lines.append(f"| HPINN / {other} | {' | '.join(row)} | ≤ {target} |")
    lines.append("")
    return lines, ratios


def _sample_table(curve: dict[str, list[dict[str, Any]]]) -> list[str]:
    lines = [
        "### Sample efficiency (test R²: against the noisy targets / against the clean truth)",
        "",
        "| training cycles | LSTM hoist | LSTM crowd | HPINN hoist | HPINN crowd | HPINN F_n |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    by_n: dict[int, dict[str, dict[str, Any]]] = {}
    for kind, rows in curve.items():
        for row in rows:
            by_n.setdefault(row["train_cycles"], {})[kind] = row
    for n in sorted(by_n):
        cells = [str(n)]
        for kind in ("lstm", "hpinn"):
            for ch in ("hoist_force", "crowd_force"):
                s = by_n[n].get(kind)
                m = _metric(s, ch) if s else None
                cl = _metric(s, ch, "clean") if s else None
                cells.append(
                    f"{_fmt(m['r2'] if m else None, 1, 4)} / {_fmt(cl['r2'] if cl else None, 1, 4)}"
                )
        fn = _metric(by_n[n]["hpinn"], "normal_resistance") if "hpinn" in by_n[n] else None
        cells.append(_fmt(fn["r2"] if fn else None, 1, 4))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def _plots(study: _Study, noise_runs: dict[float, dict[str, Any]],
           curve: dict[str, list[dict[str, Any]]]) -> list[Path]:  # fmt: skip
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hpinn.checkpoint import load_checkpoint

    files: list[Path] = []
    preds: dict[float, tuple[Any, Any]] = {}
    for noise, s in noise_runs.items():
        ds = study.dataset(noise)
        test_ids = ds.meta.split.test if ds.meta.split is not None else ds.cycle_ids
        batch = ds.to_batch(test_ids[:1])
        model = load_checkpoint(study.out / s["checkpoint"]).model
        preds[noise] = (batch, predict_batch(model, batch))
    specs = (
        ("fig9-hoist.png", "hoist_force", "hoist force (kN)", 1e3),
        ("fig10-crowd.png", "crowd_force", "crowd force (kN)", 1e3),
        ("fig11-normal-resistance.png", "normal_resistance", "F_n (kN)", 1e3),
    )
    levels = sorted(preds)
    for fname, ch, label, scale in specs:
        cols = min(3, len(levels))
        rows = math.ceil(len(levels) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
        for ax, noise in zip(axes.flat, levels, strict=False):
            batch, pred = preds[noise]
            n = int(batch.mask[0].sum())
            t = torch.arange(n) * float(batch.dt[0])
            if ch == "normal_resistance":
                truth = batch.normal_resistance[0, :n]
                noisy = None
            else:
                j = 0 if ch == "hoist_force" else 1
                truth = batch.clean_motor_forces[0, :n, j]
                noisy = batch.motor_forces[0, :n, j]
            p = getattr(pred, ch)
            if noisy is not None:
                ax.plot(t, noisy / scale, ".", ms=2, color="0.6", label="noisy target")
            ax.plot(t, truth / scale, "-", color="k", lw=1.2, label="truth")
            if p is not None:
                ax.plot(t, p[0, :n] / scale, "--", color="C3", lw=1.2, label="HPINN")
            ax.set_title(f"noise {noise * 100:.0f} %")
            ax.set_xlabel("time (s)")
            ax.set_ylabel(label)
        for ax in list(axes.flat)[len(levels) :]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7)
        fig.tight_layout()
        path = study.out / fname
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)

    # F_n scatter on the comparison set's whole test split
    s = noise_runs.get(study.c.comparison_noise) or noise_runs[levels[0]]
    ds = study.dataset(s["noise"])
    test_ids = ds.meta.split.test if ds.meta.split is not None else ds.cycle_ids
    batch = ds.to_batch(test_ids)
    pred = predict_batch(load_checkpoint(study.out / s["checkpoint"]).model, batch)
    if pred.normal_resistance is not None and batch.normal_resistance is not None:
        fig, ax = plt.subplots(figsize=(4.5, 4.5))
        x = batch.normal_resistance[batch.mask] / 1e3
        y = pred.normal_resistance[batch.mask] / 1e3
        ax.plot(x, y, ".", ms=1.5, alpha=0.4)
        lo, hi = float(min(x.min(), y.min())), float(max(x.max(), y.max()))
        ax.plot([lo, hi], [lo, hi], "k-", lw=0.8)
        ax.set_xlabel("true F_n (kN)")
        ax.set_ylabel("HPINN F_n (kN)")
        ax.set_title(f"F_n, test cycles, noise {s['noise'] * 100:.0f} %")
        fig.tight_layout()
        path = study.out / "fn-scatter.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for kind, runs in curve.items():
        ordered = sorted(runs, key=lambda r: int(r["train_cycles"]))
        xs = [r["train_cycles"] for r in ordered]
        for ch, style in (("hoist_force", "-o"), ("crowd_force", "--s")):
            ys = [(_metric(r, ch) or {}).get("r2") for r in ordered]
            ax.plot(xs, [float("nan") if y is None else y for y in ys], style,
                    label=f"{kind} {ch.split('_')[0]}")  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("training cycles")
    ax.set_ylabel("test R² (noisy targets)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = study.out / "sample-efficiency.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path)
    return files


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
    files = _plots(study, noise_runs, curve)

    table_lines, ratios = _comparison_table(config, comp)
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
    md = [
        "# Reproduction of the paper's synthetic study",
        "",
        f"Generated by `hpinn reproduce` ({'quick' if config == StudyConfig.quick() else 'full'}"
        f" settings): shovel {config.shovel}, material {config.material}, {config.n_cycles} "
        f"cycles per dataset, test share {config.test_fraction}, data seed {config.data_seed}, "
        f"training seed {config.train_seed}, {torch.get_num_threads()} torch thread(s), "
        f"{elapsed / 60:.1f} min in total. Figures: study.json.",
        "",
        *_noise_tables(config, noise_runs, ceilings),
        *table_lines,
        *_sample_table(curve),
        "### Training time (comparison set)",
        "",
        "| model | training cycles | epochs | median epoch (s) | total (s) |",
        "|---|---:|---:|---:|---:|",
        *[
            f"| {k} | {v['train_cycles']} | {v['epochs_run']} | {v['epoch_s_median']:.2f} | "
            f"{v['train_s']:.0f} |"
            for k, v in timing.items()
        ],
        "",
        "Plots: " + ", ".join(f"[{p.name}]({p.name})" for p in files),
        "",
    ]
    (out_dir / "README.md").write_text("\n".join(md))
    say(f"study done in {elapsed:.0f} s -> {out_dir / 'README.md'}")
    return StudyResult(
        out=out_dir, figures=figures, files=(out_dir / "study.json", out_dir / "README.md", *files)
    )


def report_from_summary(summary: dict[str, Any]) -> EvaluationReport | None:
    """The test `EvaluationReport` of a run summary (None when it has none)."""
    test = summary.get("test")
    return None if not test else EvaluationReport.from_dict(test)
