"""The study's plots (PNG, matplotlib Agg): Figures 9-11, the F_n scatter, sample efficiency.

matplotlib is the optional extra ``plot`` (``pip install 'hpinn[plot]'``); it is imported
inside `write_plots` so that the rest of the study (and ``hpinn --help``) does not need it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from hpinn.checkpoint import load_checkpoint
from hpinn.data import Dataset
from hpinn.evaluate.report import predict_batch
from hpinn.study.tables import metric

__all__ = ["write_plots"]


def write_plots(
    out: Path,
    dataset: Callable[[float], Dataset],
    noise_runs: dict[float, dict[str, Any]],
    curve: dict[str, list[dict[str, Any]]],
    *,
    comparison_noise: float,
) -> list[Path]:
    """Write the study's PNGs into ``out``; return their paths.

    Args:
        out: the study folder (run summaries name their checkpoints relative to it).
        dataset: noise level -> the study's dataset at that level.
        noise_runs: noise level -> the HPINN run summary at that level.
        curve: model kind -> run summaries of the sample-efficiency curve.
        comparison_noise: noise level of the F_n scatter (else the lowest level's run).
    """
    # matplotlib only here: it is the optional extra `plot` and slow to import
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list[Path] = []
    preds: dict[float, tuple[Any, Any]] = {}
    for noise, s in noise_runs.items():
        ds = dataset(noise)
        test_ids = ds.meta.split.test if ds.meta.split is not None else ds.cycle_ids
        batch = ds.to_batch(test_ids[:1])
        model = load_checkpoint(out / s["checkpoint"]).model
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
        path = out / fname
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)

    # F_n scatter on the comparison set's whole test split
    s = noise_runs.get(comparison_noise) or noise_runs[levels[0]]
    ds = dataset(s["noise"])
    test_ids = ds.meta.split.test if ds.meta.split is not None else ds.cycle_ids
    batch = ds.to_batch(test_ids)
    pred = predict_batch(load_checkpoint(out / s["checkpoint"]).model, batch)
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
        path = out / "fn-scatter.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        files.append(path)

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for kind, runs in curve.items():
        ordered = sorted(runs, key=lambda r: int(r["train_cycles"]))
        xs = [r["train_cycles"] for r in ordered]
        for ch, style in (("hoist_force", "-o"), ("crowd_force", "--s")):
            ys = [(metric(r, ch) or {}).get("r2") for r in ordered]
            ax.plot(xs, [float("nan") if y is None else y for y in ys], style,
                    label=f"{kind} {ch.split('_')[0]}")  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("training cycles")
    ax.set_ylabel("test R² (noisy targets)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "sample-efficiency.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    files.append(path)
    return files
