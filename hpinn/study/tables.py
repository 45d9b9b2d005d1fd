"""The study's Markdown tables, beside the paper's own numbers (Tables 1-3 and 5)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hpinn.evaluate.report import CHANNELS
from hpinn.study.config import StudyConfig

__all__ = [
    "PAPER_TABLE5",
    "PAPER_TABLES",
    "comparison_table",
    "fmt",
    "metric",
    "noise_tables",
    "sample_table",
    "short",
    "study_markdown",
]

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


def short(test: dict[str, Any] | None) -> str:
    if not test:
        return "no test metrics"
    noisy = test["metrics"].get("noisy", {})
    parts = []
    for ch in ("hoist_force", "crowd_force", "normal_resistance"):
        if ch in noisy and noisy[ch]["r2"] is not None:
            parts.append(f"{ch} R²={noisy[ch]['r2']:.4f}")
    return ", ".join(parts)


def metric(summary: dict[str, Any], ch: str, target: str = "noisy") -> dict[str, Any] | None:
    test = summary.get("test")
    if not test:
        return None
    got: dict[str, Any] | None = test["metrics"].get(target, {}).get(ch)
    return got


def fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x / scale:.{digits}f}"


def noise_tables(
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
            n, cl = metric(s, ch, "noisy"), metric(s, ch, "clean")
            paper = PAPER_TABLES[ch].get(round(noise, 2))
            cells = [f"{noise * 100:.0f} %"]
            for m in (n, cl):
                cells += (
                    [fmt(m["rmse"], scale), fmt(m["mae"], scale), fmt(m["r2"], 1, 4)]
                    if m
                    else ["n/a"] * 3
                )
                if m is n:
                    cells.append(fmt(ceilings.get(noise, {}).get(ch), 1, 4))
            cells += (
                [fmt(paper[0], scale), fmt(paper[1], scale), fmt(paper[2])] if paper else ["–"] * 3
            )
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def comparison_table(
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
            m, cl = metric(comp[kind], ch), metric(comp[kind], ch, "clean")
            if m is None:
                continue
            lines.append(
                f"| {kind} | {CHANNELS[ch][0]} | {m['rmse']:.4g} | {m['mae']:.4g} | "
                f"{fmt(m['r2'], 1, 4)} | {cl['rmse'] if cl else float('nan'):.4g} | "
                f"{fmt(cl['r2'] if cl else None, 1, 4)} |"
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
                h, o = metric(comp["hpinn"], ch, which), metric(comp[other], ch, which)
                r = h["rmse"] / o["rmse"] if h and o and o["rmse"] > 0 else float("nan")
                suffix = "" if which == "noisy" else "_clean"
                ratios[f"hpinn_over_{other}_{ch}{suffix}"] = r
                row.append(f"{r:.3f}")
        lines.append(f"| HPINN / {other} | {' | '.join(row)} | ≤ {target} |")
    lines.append("")
    return lines, ratios


def sample_table(curve: dict[str, list[dict[str, Any]]]) -> list[str]:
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
                m = metric(s, ch) if s else None
                cl = metric(s, ch, "clean") if s else None
                cells.append(
                    f"{fmt(m['r2'] if m else None, 1, 4)} / {fmt(cl['r2'] if cl else None, 1, 4)}"
                )
        fn = metric(by_n[n]["hpinn"], "normal_resistance") if "hpinn" in by_n[n] else None
        cells.append(fmt(fn["r2"] if fn else None, 1, 4))
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def _level_notes(config: StudyConfig) -> list[str]:
    """One line per noise level with its own HPINN options (`StudyConfig.noise_options`)."""
    lines = []
    for opt in config.noise_options:
        given = {k: v for k, v in opt.__dict__.items() if k != "noise" and v not in (None, {}, 0.0)}
        lines.append(f"HPINN options at {round(opt.noise * 100):d} % noise: `{json.dumps(given)}`.")
    return [*lines, ""] if lines else []


def study_markdown(
    config: StudyConfig,
    *,
    noise_runs: dict[float, dict[str, Any]],
    ceilings: dict[float, dict[str, float | None]],
    comparison_lines: list[str],
    curve: dict[str, list[dict[str, Any]]],
    timing: dict[str, dict[str, Any]],
    elapsed_s: float,
    threads: int,
    plots: Sequence[Path],
) -> str:
    """The study's ``README.md``: settings, the noise tables, the comparison (from
    `comparison_table`), the sample-efficiency table, training times and the plots."""
    md = [
        "# Reproduction of the paper's synthetic study",
        "",
        f"Generated by `hpinn reproduce` ({'quick' if config == StudyConfig.quick() else 'full'}"
        f" settings): shovel {config.shovel}, material {config.material}, {config.n_cycles} "
        f"cycles per dataset, test share {config.test_fraction}, data seed {config.data_seed}, "
        f"training seed {config.train_seed}, {threads} torch thread(s), "
        f"{elapsed_s / 60:.1f} min in total. Figures: study.json.",
        "",
        *_level_notes(config),
        *noise_tables(config, noise_runs, ceilings),
        *comparison_lines,
        *sample_table(curve),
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
        "Plots: " + ", ".join(f"[{p.name}]({p.name})" for p in plots),
        "",
    ]
    return "\n".join(md)
