"""Coverage of the calibrated latent intervals (issue 10 §2), per case, and their cost.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/latent_intervals.py \
        --cycles 20 --out /tmp/intervals --plot docs/img/latent-calibration.png \
        [--perturbations pair|each|each+rigid|each+shovel] [--noise 0.1] [--pooled]

Simulates, for the shipped checkpoint (WK-55, ``ore``, trained at 10 % noise), seven cases
at ``--noise`` (10 % by default): the exact configuration, and data whose TRUE shovel or
material differs from what the model believes (handle and dipper masses ×0.9 / ×1.1, sheave
±0.3 m, the robustness study's material ``face-true`` (c 4,000 Pa, γ 2,000 kg/m³, φ 38°)
instead of ``ore``, and masses ×1.1 + sheave +0.3 m + face-true combined): ``--cycles``
calibration cycles per case (seeds 100+) and as many held-out test cycles (seeds 200+, or
``--test-seed``). The
checkpoint is calibrated with ``--perturbations`` (`hpinn.uncertainty.calibrate`) per case
(q̂ the largest of the cases', the ``hpinn calibrate`` default for several files) and, with
``--pooled``, also pooled (marginal). Each calibration is tested twice on the held-out
cycles: with their measured motor forces (σ and the residual sensitivity ρ) and without
(the calibration's ``unmeasured`` part, σ only). Printed: coverage and mean width of the
90 % intervals per latent and case, the all-case coverage at the nominal levels
50/80/90/95 % (the calibration plot), the chosen normalisers, and the time of
`Predictor.predict` without and with intervals (without and with measured forces) for 1 and
64 windows of 120 samples (same process, one thread).
"""

from __future__ import annotations

import argparse
import json
import math
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hpinn.checkpoint import default_checkpoint_path, load_checkpoint
from hpinn.inference import Predictor, WindowInput
from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from hpinn.simulate import SimulationConfig, simulate
from hpinn.study.robustness import TRUE_MATERIAL
from hpinn.types import SequenceBatch
from hpinn.uncertainty import (
    DEFAULT_BLOCK_WINDOWS,
    LATENTS,
    LEVELS,
    PERTURBATION_SETS,
    Calibration,
    Sensitivities,
    batch_intervals,
    calibrate,
    concatenate_batches,
    coverage_report,
    dataset_sensitivities,
    window_blocks,
)

SHORT = {"tangential_resistance": "F_t", "normal_resistance": "F_n", "loaded_mass": "m_t"}


def cases() -> dict[str, tuple[ShovelConfig, MaterialConfig]]:
    s, ore = load_shovel("wk55"), load_material("ore")

    def masses(k: float) -> ShovelConfig:
        return replace(s, handle_mass=s.handle_mass * k, dipper_mass=s.dipper_mass * k)

    return {
        "exact": (s, ore),
        "masses x0.9": (masses(0.9), ore),
        "masses x1.1": (masses(1.1), ore),
        "sheave +0.3 m": (replace(s, sheave_x=s.sheave_x + 0.3), ore),
        "sheave -0.3 m": (replace(s, sheave_x=s.sheave_x - 0.3), ore),
        "material face-true": (s, TRUE_MATERIAL),
        "combined": (replace(masses(1.1), sheave_x=s.sheave_x + 0.3), TRUE_MATERIAL),
    }


def simulated(cycles: int, seed: int, noise: float) -> dict[str, SequenceBatch]:
    out = {}
    for i, (name, (shovel, material)) in enumerate(cases().items()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            cfg = SimulationConfig(shovel=shovel, material=material, n_cycles=cycles,
                                   noise=noise, seed=seed + i)  # fmt: skip
            out[name] = simulate(cfg).dataset.to_batch()
    return out


VARIANTS = ("dataset", "forces", "no_forces")
"""How the test cycles are given: as one file per case (with forces, the residual fitted in
blocks, `Calibration.dataset`), window by window with forces (per-window ρ), without forces."""


Tested = dict[str, tuple[SequenceBatch, Sensitivities, Sensitivities, Sensitivities]]
"""Per case: the test batch, its per-window sensitivities (``--perturbations``), its block
ones (``--dataset-perturbations``, blocks of ``--block-windows``, the case statistic) and
the same with blocks of one window (the per-window Z of the diagnostics)."""


def evaluate(cal: Calibration, test: Tested, variant: str) -> dict[str, Any]:
    """Coverage per case (90 %) and over all cases (sample-weighted) at every level."""
    per_case_levels: dict[str, dict[str, Any]] = {}
    for name, (b, sens, block, _) in test.items():
        rho = sens.rho if variant != "no_forces" else None
        dataset = variant == "dataset"
        rho_block = block.rho_block if dataset else None
        case_z = block.case_z if dataset else None
        per_case_levels[name] = {
            f"{lv:g}": coverage_report(
                batch_intervals(sens.nominal, sens.sigma, b, cal, lv, rho, rho_block, block.sigma,
                                case_z),
                b,
            )
            for lv in LEVELS
        }  # fmt: skip
    levels: dict[str, dict[str, dict[str, float]]] = {}
    for lv in LEVELS:
        key = f"{lv:g}"
        levels[key] = {}
        for n in LATENTS:
            reps = [t[key][n] for t in per_case_levels.values()]
            total = sum(r["samples"] for r in reps)
            levels[key][n] = {
                "coverage": sum(r["coverage"] * r["samples"] for r in reps) / total,
                "mean_width": sum(r["mean_width"] * r["samples"] for r in reps) / total,
                "samples": total,
            }
    per_case = {name: t["0.9"] for name, t in per_case_levels.items()}
    return {"per_case": per_case, "levels": levels, "per_case_levels": per_case_levels}


WRONG = ("material face-true", "combined")
"""The cases whose true material differs from the model's."""


def _auc(wrong: np.ndarray, right: np.ndarray) -> float:
    """P(a wrong-material value > a right-material one) (ties count half): 1 separates."""
    w, r = np.asarray(wrong), np.asarray(right)
    w, r = w[np.isfinite(w)][:, None], r[np.isfinite(r)][None, :]
    if w.size == 0 or r.size == 0:
        return math.nan
    return float(np.mean((w > r) + 0.5 * (w == r)))


def diagnostics(test: Tested) -> dict[str, Any]:
    """Per case and latent, RMS over the scored samples of the error |y − ŷ|, of σ, of ρ
    (per window) and of the block ρ; the case statistic Z (`case_statistic`, blocks of
    ``--block-windows``) and the mean of the per-window Z (the same statistic of each
    window alone, `each+rigid`): what a normaliser or a case type can follow. ``auc``: how
    well each statistic separates the wrong-material windows (or blocks, or cases) from the
    right ones (P(wrong > right); 0.5: not at all, 1: fully)."""
    out: dict[str, Any] = {}
    stats: dict[str, dict[str, dict[str, list[float]]]] = {}
    for case, (b, sens, blocks, alone) in test.items():
        out[case] = {}
        mask = b.mask.numpy()
        for n in LATENTS:
            m = mask & ((b.depth.numpy() > 0) | (n == "loaded_mass"))
            err = getattr(b, n).double().numpy() - sens.nominal[n]
            rho = sens.rho[n] if sens.rho is not None else np.full_like(err, np.nan)
            block = (
                blocks.rho_block[n] if blocks.rho_block is not None else np.full_like(err, np.nan)
            )
            z_case = float(blocks.case_z[n][0]) if blocks.case_z is not None else math.nan
            zw = _block_z(alone, n, mask, 1)  # each window alone: its own fit
            zb = _block_z(blocks, n, mask, BLOCKS[0])
            kind = "wrong" if case in WRONG else "right"
            for label, values in (("window", zw), ("block", zb), ("case", np.array([z_case]))):
                stats.setdefault(n, {}).setdefault(label, {"wrong": [], "right": []})[kind].extend(
                    float(v) for v in values
                )
            out[case][SHORT[n]] = {
                "err": float(np.sqrt(np.mean(err[m] ** 2))),
                "sigma": float(np.sqrt(np.mean(sens.sigma[n][m] ** 2))),
                "rho": float(np.sqrt(np.mean(rho[m] ** 2))),
                "rho_block": float(np.sqrt(np.nanmean(block[m] ** 2))),
                "z_case": z_case,
                "z_window_mean": float(np.mean(zw)) if zw.size else math.nan,
                "z_block_max": float(np.max(zb)) if zb.size else math.nan,
                "z_block_min": float(np.min(zb)) if zb.size else math.nan,
            }
    auc = {
        SHORT[n]: {
            label: _auc(np.array(v["wrong"]), np.array(v["right"]))
            for label, v in per.items()
            if v["wrong"] and v["right"]
        }
        for n, per in stats.items()
    }
    return {"cases": out, "auc": auc}


def _block_z(sens: Sensitivities, name: str, mask: np.ndarray, size: int) -> np.ndarray:
    """Z_b of every block of ``size`` windows of one case (`window_blocks`, one case)."""
    if sens.rho_block is None or sens.block_sd is None:
        return np.array([])
    labels = window_blocks(mask.shape[0], size)
    out = []
    for lab in np.unique(labels[labels >= 0]):
        w = labels == lab
        num = float(np.sum(np.nan_to_num(sens.rho_block[name][w][mask[w]]) ** 2))
        den = float(np.sum(np.nan_to_num(sens.block_sd[name][w][mask[w]]) ** 2))
        out.append(math.sqrt(num / den) if den > 0 else math.nan)
    return np.array(out)


BLOCKS = [DEFAULT_BLOCK_WINDOWS]
"""The block size of the run (set by `main`; `_block_z` reads it)."""


def scales(cal: Calibration) -> dict[str, Any]:
    """The chosen normalisers (floor, a, b) and q̂ at 90 %, with and without forces."""
    out: dict[str, Any] = {}
    biased = None if cal.dataset is None else cal.dataset.biased
    for label, c in (
        ("dataset", cal.dataset),
        ("dataset, biased type", biased),
        ("forces", cal),
        ("no forces", cal.for_unmeasured()),
    ):
        if c is not None:
            out[label] = {
                SHORT[n]: {**c.scale(n)._asdict(), "q90": c.q(n, 0.9)}
                for n in LATENTS
                if n in c.floors
            }
    if cal.dataset is not None and cal.dataset.gates:
        out["gates"] = {SHORT[n]: z for n, z in cal.dataset.gates.items()}
    return out


def cost(ckpt: Path, cal: Calibration, repeats: int) -> dict[str, float]:
    from hpinn.checkpoint import set_uncertainty

    set_uncertainty(ckpt, cal.to_dict())
    p = Predictor.from_checkpoint(ckpt)
    s = np.linspace(0.0, 1.0, 120)
    w = WindowInput(psi=0.3 + 0.5 * s, r=9.5 + 2.0 * s, depth=np.sin(np.pi * s) * 2.0, dt=0.1)
    [ref] = p.predict([w])
    meas = (ref.hoist_force * 1.05, ref.crowd_force * 0.95)  # any finite forces: timing only
    out: dict[str, float] = {}
    for n in (1, 64):
        ws = [w] * n
        runs: dict[str, dict[str, Any]] = {
            "plain": {},
            "intervals": {"intervals": True},
            "intervals_forces": {"intervals": True, "measured": [meas] * n},
        }
        for _ in range(2):
            for kw in runs.values():
                p.predict(ws, **kw)
        for label, kw in runs.items():
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                p.predict(ws, **kw)
                times.append(time.perf_counter() - t0)
            out[f"{n}w_{label}_ms"] = float(np.median(times) * 1e3)
        out[f"{n}w_ratio"] = out[f"{n}w_intervals_ms"] / out[f"{n}w_plain_ms"]
        out[f"{n}w_ratio_forces"] = out[f"{n}w_intervals_forces_ms"] / out[f"{n}w_plain_ms"]
    return out


def dataset_cost(
    model: Any, batch: SequenceBatch, cal: Calibration, repeats: int
) -> dict[str, float]:
    """`dataset_intervals` (the ``hpinn predict`` path) on a batch, with forces (blocks) and
    without, against the plain forward pass of the same batch (ms, median; one process)."""
    from hpinn.uncertainty import dataset_intervals

    def plain() -> None:
        with torch.inference_mode():
            model(batch)

    def bare() -> None:
        dataset_intervals(model, batch, cal, use_forces=False)

    def blocks() -> None:
        dataset_intervals(model, batch, cal)

    runs = {"plain": plain, "intervals": bare, "intervals_blocks": blocks}
    for f in runs.values():
        f()
    out: dict[str, float] = {"windows": float(batch.batch_size)}
    for label, f in runs.items():
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f()
            times.append(time.perf_counter() - t0)
        out[f"{label}_ms"] = float(np.median(times) * 1e3)
    out["ratio"] = out["intervals_ms"] / out["plain_ms"]
    out["ratio_blocks"] = out["intervals_blocks_ms"] / out["plain_ms"]
    return out


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        (m, title)
        for m, title in (
            ("per_case", "per case, case types (new default)"),
            ("per_case_one_type", "per case, one type (second round)"),
            ("pooled", "pooled, case types"),
        )
        if m in result
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.4), sharey=True,
                             squeeze=False)  # fmt: skip
    nominal = np.array(LEVELS)
    first = result["test_seeds"][0]
    for ax, (mode, title) in zip(axes[0], panels, strict=True):
        ev, win = result[mode][first]["dataset"], result[mode][first]["forces"]
        ax.plot([0.4, 1.0], [0.4, 1.0], color="0.6", lw=1, ls="--", label="ideal")
        ax.axhspan(0.85, 0.95, xmin=0, xmax=1, color="0.92")
        for name, color in zip(LATENTS, ("C0", "C1", "C2"), strict=True):
            agg = [ev["levels"][f"{lv:g}"][name]["coverage"] for lv in LEVELS]
            ax.plot(nominal, agg, "o-", color=color, lw=2,
                    label=f"{SHORT[name]} (all cases, per file)")  # fmt: skip
            agg = [win["levels"][f"{lv:g}"][name]["coverage"] for lv in LEVELS]
            ax.plot(nominal, agg, "x:", color=color, lw=1.2,
                    label=f"{SHORT[name]} (all cases, per window)")  # fmt: skip
            for table in ev["per_case_levels"].values():
                ys = [table[f"{lv:g}"][name]["coverage"] for lv in LEVELS]
                ax.plot(nominal, ys, "-", color=color, lw=0.6, alpha=0.45)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("nominal level")
        ax.set_xlim(0.45, 1.0)
        ax.set_ylim(0.3, 1.01)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("coverage on held-out cycles")
    axes[0][0].legend(loc="lower right", fontsize=7)
    fig.suptitle(f"Latent intervals of wk55-hpinn ({result['noise']:.0%} noise; per window: "
                 f"{result['perturbations']}; per file: {result['dataset_perturbations']}, blocks "
                 f"of {result['block_windows']}; test seeds {first}+): coverage vs nominal level\n"
                 "(thin: the 7 cases, per file; band 85–95 %)", fontsize=9)  # fmt: skip
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cell(rep: dict[str, Any], n: str) -> str:
    unit = "t" if n == "loaded_mass" else "kN"
    return f"{rep[n]['coverage']:.3f} / {rep[n]['mean_width'] / 1e3:.1f} {unit}"


def markdown(result: dict[str, Any]) -> str:
    lines: list[str] = []
    seeds = result["test_seeds"]
    first = seeds[0]
    pairs = [("per_case", "per_case_one_type"), ("pooled", "pooled_one_type")]
    for new, old in pairs:
        if new not in result:
            continue
        a, b = result[new][first]["dataset"], result[old][first]["dataset"]
        lines += [f"**{new.replace('_', ' ')}, per file (blocks of {result['block_windows']}), "
                  f"test seeds {first}+**: case types (new) | one type (second round); "
                  "coverage / mean width at 90 %", "",
                  "| case | new F_t | F_n | m_t | previous F_t | F_n | m_t |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        rows_a = {**a["per_case"], "all cases": a["levels"]["0.9"]}
        rows_b = {**b["per_case"], "all cases": b["levels"]["0.9"]}
        for case in rows_a:
            cells = [_cell(rows_a[case], n) for n in LATENTS]
            cells += [_cell(rows_b[case], n) for n in LATENTS]
            lines.append(f"| {case} | " + " | ".join(cells) + " |")
        lines.append("")
        if len(seeds) > 1:
            lines += [f"**{new.replace('_', ' ')}, per file: coverage at 90 % over the test sets "
                      f"(seeds {', '.join(f'{s}+' for s in seeds)}), lowest–highest**", "",
                      "| case | new F_t | F_n | m_t | previous F_t | F_n | m_t |",
                      "|---|---|---|---|---|---|---|"]  # fmt: skip
            for case in [*list(a["per_case"]), "all cases"]:
                cells = []
                for mode in (new, old):
                    for n in LATENTS:
                        vals = [
                            (
                                result[mode][s]["dataset"]["levels"]["0.9"][n]
                                if case == "all cases"
                                else result[mode][s]["dataset"]["per_case"][case][n]
                            )["coverage"]
                            for s in seeds
                        ]
                        cells.append(f"{min(vals):.3f}–{max(vals):.3f}")
                lines.append(f"| {case} | " + " | ".join(cells) + " |")
            lines.append("")
    ev = result["per_case"][first]
    for variant in ("forces", "no_forces"):
        rep = ev[variant]
        lines += [f"**per window ({variant.replace('_', ' ')}), per case, test seeds {first}+** "
                  "(unchanged method)", "", "| case | F_t | F_n | m_t |",
                  "|---|---|---|---|"]  # fmt: skip
        for case, r in {**rep["per_case"], "all cases": rep["levels"]["0.9"]}.items():
            lines.append(f"| {case} | " + " | ".join(_cell(r, n) for n in LATENTS) + " |")
        lines.append("")
    lines += ["**Calibration plot** (all cases, test seeds "
              f"{first}+): coverage at the nominal level", "",
              "| nominal | per file, new: F_t | F_n | m_t | per file, previous: F_t | F_n | m_t "
              "| per window: F_t | F_n | m_t |",
              "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for lv in LEVELS:
        cells = []
        for table in (
            result["per_case"][first]["dataset"],
            result["per_case_one_type"][first]["dataset"],
            result["per_case"][first]["forces"],
        ):
            cells += [f"{table['levels'][f'{lv:g}'][n]['coverage']:.3f}" for n in LATENTS]
        lines.append(f"| {lv:.0%} | " + " | ".join(cells) + " |")
    lines.append("")
    for mode in ("per_case", "per_case_one_type", "pooled", "pooled_one_type"):
        if mode in result:
            lines.append(f"normalisers ({mode}): {json.dumps(result[mode]['scales'])}")
    lines += ["", f"Diagnostics (test seeds {first}+): RMS error / σ / ρ per window / block ρ "
              "(F_t, F_n in kN in the pile; m_t in t); case Z; per-window Z (mean); block Z "
              "(lowest–highest)", "",
              "| case | F_t | F_n | m_t |", "|---|---|---|---|"]  # fmt: skip
    for case, row in result["diagnostics"]["cases"].items():
        cells = []
        for n in LATENTS:
            r = row[SHORT[n]]
            cells.append(
                " / ".join(f"{r[k] / 1e3:.3g}" for k in ("err", "sigma", "rho", "rho_block"))
                + f"; Z {r['z_case']:.2f}; window {r['z_window_mean']:.2f}; "
                f"blocks {r['z_block_min']:.2f}–{r['z_block_max']:.2f}"
            )
        lines.append(f"| {case} | " + " | ".join(cells) + " |")
    lines += ["", "Separation of the wrong material (P(Z wrong > Z right); 0.5: none, 1: full): "
              + json.dumps(result["diagnostics"]["auc"])]  # fmt: skip
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--cycles", type=int, default=20, help="cycles per case and split")
    ap.add_argument("--noise", type=float, default=0.10)
    ap.add_argument(
        "--perturbations",
        default="pair",
        choices=sorted(PERTURBATION_SETS),
        help="perturbation set of the sensitivities (hpinn calibrate's option)",
    )
    ap.add_argument("--pooled", action="store_true", help="also calibrate pooled (marginal)")
    ap.add_argument(
        "--dataset-perturbations",
        default="each+rigid",
        choices=sorted(PERTURBATION_SETS),
        help="perturbation set of the dataset calibration (blocks of windows)",
    )
    ap.add_argument("--block-windows", type=int, default=DEFAULT_BLOCK_WINDOWS,
                    help="windows per block of the dataset calibration's residual fit")  # fmt: skip
    ap.add_argument("--calibration-cycles", type=int, default=None,
                    help="calibration cycles per case (default: --cycles)")  # fmt: skip
    ap.add_argument("--test-seed", type=str, default="200",
                    help="first seed of the held-out cycles (calibration: 100); several, "
                    "comma-separated: one test set each (e.g. 200,300,400)")  # fmt: skip
    ap.add_argument("--repeats", type=int, default=10, help="timing repeats (0: no timing)")
    ap.add_argument("--out", type=Path, default=Path("/tmp/latent-intervals"))
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the calibration plot")
    args = ap.parse_args()  # fmt: skip
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    perturbations = PERTURBATION_SETS[args.perturbations]
    seeds = [int(x) for x in str(args.test_seed).split(",") if x.strip()]
    calib = simulated(args.calibration_cycles or args.cycles, 100, args.noise)
    model = load_checkpoint(default_checkpoint_path()).model
    joined = concatenate_batches(list(calib.values()))
    groups = [name for name, b in calib.items() for _ in range(b.batch_size)]
    n, block_set = args.block_windows, PERTURBATION_SETS[args.dataset_perturbations]
    BLOCKS[0] = n
    sens = dataset_sensitivities(model, joined, perturbations)
    bsens = dataset_sensitivities(model, joined, block_set, block_windows=n, cases=groups)
    result: dict[str, Any] = {"cycles_per_case": args.cycles, "noise": args.noise,
                              "perturbations": args.perturbations, "block_windows": n,
                              "dataset_perturbations": args.dataset_perturbations,
                              "test_seeds": seeds,
                              "calibration_cycles_per_case": args.calibration_cycles
                              or args.cycles}  # fmt: skip
    common = {"perturbations": perturbations, "sensitivities": sens, "block_windows": n,
              "cases": groups, "dataset_perturbations": block_set,
              "block_sensitivities": bsens}  # fmt: skip
    cals = {
        "per_case": calibrate(model, joined, groups=groups, **common),
        "per_case_one_type": calibrate(model, joined, groups=groups, case_types=False, **common),
    }
    if args.pooled:
        cals["pooled"] = calibrate(model, joined, **common)
        cals["pooled_one_type"] = calibrate(model, joined, case_types=False, **common)
    for mode, cal in cals.items():
        result[mode] = {"scales": scales(cal), "calibration": cal.to_dict()}
    test: dict[str, SequenceBatch] = {}
    for k, seed in enumerate(seeds):
        test = simulated(args.cycles, seed, args.noise)
        tested: Tested = {
            name: (b, dataset_sensitivities(model, b, perturbations),
                   dataset_sensitivities(model, b, block_set, block_windows=n),
                   dataset_sensitivities(model, b, block_set, block_windows=1) if k == 0
                   else Sensitivities({}, {}, None))
            for name, b in test.items()
        }  # fmt: skip
        if k == 0:
            result["diagnostics"] = diagnostics(tested)
        for mode, cal in cals.items():
            variants = VARIANTS if k == 0 else ("dataset",)
            result[mode][seed] = {v: evaluate(cal, tested, v) for v in variants}
        if k == 0:
            first_test = test
    if args.repeats > 0:
        import shutil

        ckpt = args.out / "wk55-hpinn-calibrated"
        shutil.rmtree(ckpt, ignore_errors=True)
        shutil.copytree(default_checkpoint_path(), ckpt)
        result["cost"] = cost(ckpt, cals["per_case"], args.repeats)
        big = next(iter(first_test.values())).select(slice(0, 64))
        result["dataset_cost"] = dataset_cost(model, big, cals["per_case"], args.repeats)
    result["wall_s"] = time.perf_counter() - t0
    (args.out / "latent_intervals.json").write_text(json.dumps(result, indent=1) + "\n")
    if args.plot is not None:
        plot(result, args.plot)
    print(markdown(result))
    if "cost" in result:
        print(f"cost ({args.perturbations}):", json.dumps(result["cost"]))
        print(f"dataset cost ({args.perturbations}):", json.dumps(result["dataset_cost"]))
    print(f"wall {result['wall_s']:.1f} s; results: {args.out / 'latent_intervals.json'}")


if __name__ == "__main__":
    main()
