"""Coverage of the calibrated latent intervals (issue 10 §2), per case, and their cost.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/latent_intervals.py \
        --cycles 20 --out /tmp/intervals --plot docs/img/latent-calibration.png

Simulates, for the shipped checkpoint (WK-55, ``ore``, trained at 10 % noise), seven cases
at 10 % noise: the exact configuration, and data whose TRUE shovel or material differs from
what the model believes (handle and dipper masses ×0.9 / ×1.1, sheave ±0.3 m, the robustness
study's material ``face-true`` (c 4,000 Pa, γ 2,000 kg/m³, φ 38°) instead of ``ore``, and
masses ×1.1 + sheave +0.3 m + face-true combined): ``--cycles`` calibration cycles per case
(seeds 100+) and as many held-out test cycles (seeds 200+). The checkpoint is calibrated
twice with the default perturbation pair (`hpinn.uncertainty.calibrate`): per case (q̂ the
largest of the cases', the ``hpinn calibrate`` default for several files) and pooled
(marginal); and per case with the six one-at-a-time perturbations (``each``) for comparison.
Printed: coverage and mean width of the 90 % intervals per latent and case on the test
cycles, the coverage at the nominal levels 50/80/90/95 % (the calibration plot), and the
time of `Predictor.predict` without and with intervals for 1 and 64 windows of 120 samples
(same process, one thread).
"""

from __future__ import annotations

import argparse
import json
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
    LATENTS,
    LEVELS,
    MATERIAL_EACH,
    Calibration,
    calibrate,
    concatenate_batches,
    coverage_report,
    dataset_intervals,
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


def evaluate(model: Any, cal: Calibration, test: dict[str, SequenceBatch]) -> dict[str, Any]:
    per_case = {
        name: coverage_report(dataset_intervals(model, b, cal), b) for name, b in test.items()
    }
    everything = concatenate_batches(list(test.values()))
    levels = {
        f"{lv:g}": coverage_report(dataset_intervals(model, everything, cal, level=lv), everything)
        for lv in LEVELS
    }
    per_case_levels = {
        name: {
            f"{lv:g}": coverage_report(dataset_intervals(model, b, cal, level=lv), b)
            for lv in LEVELS
        }
        for name, b in test.items()
    }
    return {"per_case": per_case, "levels": levels, "per_case_levels": per_case_levels}


def cost(ckpt: Path, cal: Calibration, repeats: int) -> dict[str, float]:
    from hpinn.checkpoint import set_uncertainty

    set_uncertainty(ckpt, cal.to_dict())
    p = Predictor.from_checkpoint(ckpt)
    s = np.linspace(0.0, 1.0, 120)
    w = WindowInput(psi=0.3 + 0.5 * s, r=9.5 + 2.0 * s, depth=np.sin(np.pi * s) * 2.0, dt=0.1)
    out: dict[str, float] = {}
    for n in (1, 64):
        ws = [w] * n
        for _ in range(2):
            p.predict(ws)
            p.predict(ws, intervals=True)
        for label, kw in (("plain", {}), ("intervals", {"intervals": True})):
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                p.predict(ws, **kw)
                times.append(time.perf_counter() - t0)
            out[f"{n}w_{label}_ms"] = float(np.median(times) * 1e3)
        out[f"{n}w_ratio"] = out[f"{n}w_intervals_ms"] / out[f"{n}w_plain_ms"]
    return out


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.4), sharey=True)
    nominal = np.array(LEVELS)
    for ax, mode in zip(axes, ("per_case", "pooled"), strict=True):
        ev = result[mode]
        ax.plot([0.4, 1.0], [0.4, 1.0], color="0.6", lw=1, ls="--", label="ideal")
        ax.axhspan(0.85, 0.95, xmin=0, xmax=1, color="0.92")
        for name, color in zip(LATENTS, ("C0", "C1", "C2"), strict=True):
            agg = [ev["levels"][f"{lv:g}"][name]["coverage"] for lv in LEVELS]
            ax.plot(nominal, agg, "o-", color=color, lw=2, label=f"{SHORT[name]} (all cases)")
            for table in ev["per_case_levels"].values():
                ys = [table[f"{lv:g}"][name]["coverage"] for lv in LEVELS]
                ax.plot(nominal, ys, "-", color=color, lw=0.6, alpha=0.45)
        ax.set_title(f"calibrated {'per case (default)' if mode == 'per_case' else 'pooled'}")
        ax.set_xlabel("nominal level")
        ax.set_xlim(0.45, 1.0)
        ax.set_ylim(0.3, 1.01)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("coverage on held-out cycles")
    axes[0].legend(loc="lower right", fontsize=8)
    fig.suptitle("Latent intervals of wk55-hpinn: coverage vs nominal level "
                 "(thin lines: the 7 cases; band 85–95 %)", fontsize=10)  # fmt: skip
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(result: dict[str, Any]) -> str:
    lines = []
    for mode in ("per_case", "pooled", "per_case_each"):
        ev = result[mode]
        lines += [f"**{mode}** (90 % intervals, held-out cycles; coverage / mean width)", "",
                  "| case | F_t | F_n | m_t |", "|---|---|---|---|"]  # fmt: skip
        rows = {**ev["per_case"], "all cases": ev["levels"]["0.9"]}
        for case, rep in rows.items():
            cells = [
                f"{rep[n]['coverage']:.3f} / {rep[n]['mean_width'] / 1e3:.1f} "
                f"{'t' if n == 'loaded_mass' else 'kN'}"
                for n in LATENTS
            ]
            lines.append(f"| {case} | " + " | ".join(cells) + " |")
        lines += ["", "| nominal | F_t | F_n | m_t |", "|---|---|---|---|"]
        for lv in LEVELS:
            rep = ev["levels"][f"{lv:g}"]
            lines.append(
                f"| {lv:.0%} | " + " | ".join(f"{rep[n]['coverage']:.3f}" for n in LATENTS) + " |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=20, help="cycles per case and split")
    ap.add_argument("--noise", type=float, default=0.10)
    ap.add_argument("--repeats", type=int, default=10, help="timing repeats")
    ap.add_argument("--out", type=Path, default=Path("/tmp/latent-intervals"))
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the calibration plot")
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    calib, test = simulated(args.cycles, 100, args.noise), simulated(args.cycles, 200, args.noise)
    model = load_checkpoint(default_checkpoint_path()).model
    joined = concatenate_batches(list(calib.values()))
    groups = [name for name, b in calib.items() for _ in range(b.batch_size)]
    result: dict[str, Any] = {"cycles_per_case": args.cycles, "noise": args.noise}
    cals = {"per_case": calibrate(model, joined, groups=groups), "pooled": calibrate(model, joined)}
    for mode, cal in cals.items():
        result[mode] = evaluate(model, cal, test)
        result[mode]["calibration"] = cal.to_dict()
    import shutil

    ckpt = args.out / "wk55-hpinn-calibrated"
    shutil.rmtree(ckpt, ignore_errors=True)
    shutil.copytree(default_checkpoint_path(), ckpt)
    result["cost"] = cost(ckpt, cals["per_case"], args.repeats)
    # the six one-at-a-time material perturbations, for comparison (coverage, width, cost)
    each = calibrate(model, joined, groups=groups, perturbations=MATERIAL_EACH)
    result["per_case_each"] = evaluate(model, each, test)
    result["cost_each"] = cost(ckpt, each, args.repeats)
    result["wall_s"] = time.perf_counter() - t0
    (args.out / "latent_intervals.json").write_text(json.dumps(result, indent=1) + "\n")
    if args.plot is not None:
        plot(result, args.plot)
    print(markdown(result))
    print("cost (pair, the default):", json.dumps(result["cost"]))
    print("cost (each):", json.dumps(result["cost_each"]))
    print(f"wall {result['wall_s']:.1f} s; calibrated checkpoint copy: {ckpt}")


if __name__ == "__main__":
    main()
