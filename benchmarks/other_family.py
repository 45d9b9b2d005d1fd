"""Analytical vs LSTM vs HPINN on the second trajectory family and F_n law (issue 10 §1).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/other_family.py \
        --cycles 300 --noise 0.05 --epochs 60 --out /tmp/other-family

Simulates `hpinn.simulate.families.other_family_config` on the WK-55 with the shipped ``ore``:
crowd-first minimum-jerk tip paths of 12–16 s (a duration per cycle) and the ``lip-bearing``
hidden F_n law, which is not proportional to F_t (docs/physics.md §8.11). The models are told
the exact shovel and material (the file's metadata); they know nothing of the family or the
law. Each kind is trained by `hpinn.train.fit` on the recorded split and scored on the test
cycles against the clean truth: F_n, F_t, m_t R² (mean per cycle) and RMSE, hoist and crowd R²
and RMSE. The row ``k·F_t (truth)`` is the best constant ratio F_n = k F_t fitted by least
squares on the test cycles' true F_t and F_n (a reference, not a model).
``--normal-inputs cut`` trains the HPINN with `HPINNConfig(normal_inputs="cut")`.
``--default-family`` runs the same protocol on the simulator's default family (sextic paths,
16 s, default law) for
comparison. All rows from one process; the machine may be loaded (compare figures, not times).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

from hpinn.data import Dataset
from hpinn.models import HPINNConfig
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate import SimulationConfig, simulate
from hpinn.simulate.families import other_family_config
from hpinn.train import TrainConfig, fit

CHANNELS = {
    "F_n": "normal_resistance",
    "F_t": "tangential_resistance",
    "m_t": "loaded_mass",
    "hoist": "hoist_force",
    "crowd": "crowd_force",
}


def _ratio_reference(data: Dataset, test: list[str]) -> dict[str, float]:
    """R² (mean per cycle) and RMSE of F_n = k F_t with k fitted on the test truth."""
    cycles = [data.cycle(c) for c in test]
    f_t = np.concatenate([c["tangential_resistance"] for c in cycles])
    f_n = np.concatenate([c["normal_resistance"] for c in cycles])
    k = float(f_n @ f_t / (f_t @ f_t))
    r2 = []
    for cyc in cycles:
        y, p = cyc["normal_resistance"], k * cyc["tangential_resistance"]
        ss = float(((y - y.mean()) ** 2).sum())
        if ss > 0:
            r2.append(1.0 - float(((y - p) ** 2).sum()) / ss)
    rmse = float(np.sqrt(np.mean((f_n - k * f_t) ** 2)))
    return {"k": k, "F_n_r2": float(np.mean(r2)), "F_n_rmse": rmse}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--patience", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0, help="training seed (the data's is 0)")
    ap.add_argument("--kinds", default="analytical,lstm,hpinn")
    ap.add_argument("--default-family", action="store_true",
                    help="the default family (sextic, default law), 16 s cycles")  # fmt: skip
    ap.add_argument("--normal-inputs", default="motion", help="HPINNConfig.normal_inputs")
    ap.add_argument("--out", type=Path, default=Path("/tmp/other-family"))
    args = ap.parse_args()
    shovel, material = load_shovel("wk55"), load_material("ore")
    config = other_family_config(shovel, material, n_cycles=args.cycles, noise=args.noise)
    if args.default_family:
        config = SimulationConfig(shovel=shovel, material=material, n_cycles=args.cycles,
                                  noise=args.noise, duration=config.duration)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        sim = simulate(config)
    data = sim.dataset
    lengths = data.cycle_lengths()
    print(f"family {config.trajectory_family} / {config.normal_law}: {data.n_cycles} cycles, "
          f"{lengths.min()}-{lengths.max()} samples, resampled {100 * sim.resample_rate:.0f} %",
          flush=True)  # fmt: skip
    assert data.meta.split is not None
    rows: dict[str, dict[str, float | int | bool | None]] = {}
    for kind in args.kinds.split(","):
        t0 = time.perf_counter()
        model = HPINNConfig(normal_inputs=args.normal_inputs) if kind == "hpinn" else None
        cfg = TrainConfig(model_kind=kind, epochs=args.epochs, patience=args.patience,
                          threads=args.threads, seed=args.seed, model=model)  # fmt: skip
        result = fit(cfg, data, args.out / kind)
        clean = result.metrics["test"]["metrics"]["clean"]
        row: dict[str, float | int | bool | None] = {}
        for short, channel in CHANNELS.items():
            block = clean.get(channel, {})
            row[f"{short}_r2"] = block.get("r2")
            row[f"{short}_rmse"] = block.get("rmse")
        row.update(epochs=result.epochs_run, still_improving=result.still_improving,
                   train_s=round(time.perf_counter() - t0, 1))  # fmt: skip
        rows[kind] = row
        print(kind, json.dumps(row), flush=True)
    reference = _ratio_reference(data, list(data.meta.split.test))
    print("k*F_t (truth)", json.dumps(reference))
    header = ("model", "F_n R²", "F_n RMSE kN", "F_t R²", "m_t R²", "hoist R²", "hoist RMSE kN",
              "crowd R²", "crowd RMSE kN")  # fmt: skip
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))

    def f(v: object, scale: float = 1.0, digits: int = 4) -> str:
        return "–" if v is None else f"{float(v) / scale:.{digits}f}"  # type: ignore[arg-type]

    for kind, r in rows.items():
        print(f"| {kind} | {f(r['F_n_r2'])} | {f(r['F_n_rmse'], 1e3, 1)} | {f(r['F_t_r2'])} | "
              f"{f(r['m_t_r2'])} | {f(r['hoist_r2'])} | {f(r['hoist_rmse'], 1e3, 1)} | "
              f"{f(r['crowd_r2'])} | {f(r['crowd_rmse'], 1e3, 1)} |")  # fmt: skip
    print(f"| k·F_t (truth, k = {reference['k']:.3f}) | {reference['F_n_r2']:.4f} | "
          f"{reference['F_n_rmse'] / 1e3:.1f} | – | – | – | – | – | – |")  # fmt: skip


if __name__ == "__main__":
    main()
