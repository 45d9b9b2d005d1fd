"""HPINN vs the analytical method vs the LSTM on the ``field`` scenario (a Table-5 analogue).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/field_comparison.py \
        --cycles 300 --noise 0.10 --epochs 60 --out /tmp/field-cmp

Simulates the field scenario (`hpinn.simulate.field`: material varying along the face with
fragments, spillage and bulking, drive friction, sensor lag) on the WK-55 with the shipped
``ore`` as nominal material, trains the three kinds with `hpinn.train.fit` on the recorded
split, and prints, against the clean truth of the test cycles, the hoist and crowd RMSE, the
ratios HPINN/analytical and HPINN/LSTM, and the latent R² (mean per cycle). All runs side by
side in one process; the machine may be loaded (figures are ratios of one run).
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate import SimulationConfig, simulate
from hpinn.simulate.field import FieldEffects
from hpinn.train import TrainConfig, fit


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--noise", type=float, default=0.10)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--patience", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--classic", action="store_true", help="the classic scenario instead")
    ap.add_argument("--out", type=Path, default=Path("/tmp/field-cmp"))
    args = ap.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        sim = simulate(SimulationConfig(
            shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=args.cycles,
            noise=args.noise, seed=0, field=None if args.classic else FieldEffects(),
        ))  # fmt: skip
    data = sim.dataset
    rows: dict[str, dict[str, float | None]] = {}
    for kind in ("analytical", "lstm", "hpinn"):
        t0 = time.perf_counter()
        cfg = TrainConfig(model_kind=kind, epochs=args.epochs, patience=args.patience,
                          threads=args.threads, seed=0)  # fmt: skip
        result = fit(cfg, data, args.out / kind)
        clean = result.metrics["test"]["metrics"]["clean"]
        noisy = result.metrics["test"]["metrics"]["noisy"]

        def get(block: dict[str, dict[str, float | None]], ch: str, m: str) -> float | None:
            return block.get(ch, {}).get(m)

        rows[kind] = {
            "hoist_rmse": get(clean, "hoist_force", "rmse"),
            "crowd_rmse": get(clean, "crowd_force", "rmse"),
            "hoist_r2": get(clean, "hoist_force", "r2"),
            "crowd_r2": get(clean, "crowd_force", "r2"),
            "F_n_r2": get(noisy, "normal_resistance", "r2"),
            "F_t_r2": get(noisy, "tangential_resistance", "r2"),
            "m_t_r2": get(noisy, "loaded_mass", "r2"),
            "epochs": result.epochs_run,
            "still_improving": result.still_improving,
            "train_s": time.perf_counter() - t0,
        }
        print(kind, json.dumps(rows[kind]), flush=True)
    h, a, lstm = rows["hpinn"], rows["analytical"], rows["lstm"]
    ratios = {}
    for ch in ("hoist_rmse", "crowd_rmse"):
        hv, av, lv = h[ch], a[ch], lstm[ch]
        if hv is not None and av is not None and lv is not None:
            ratios[f"{ch} hpinn/analytical"] = hv / av
            ratios[f"{ch} hpinn/lstm"] = hv / lv
    name = "classic" if args.classic else "field"
    print(json.dumps({"scenario": name, "noise": args.noise, "cycles": args.cycles,
                      "rows": rows, "ratios": ratios}, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
