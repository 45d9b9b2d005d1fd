"""HPINN vs the analytical method vs the LSTM on the ``field`` scenario (a Table-5 analogue).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/field_comparison.py \
        --cycles 300 --noise 0.10 --epochs 60 --out /tmp/field-cmp

Simulates the field scenario (`hpinn.simulate.field`: material varying along the face with
fragments, spillage and bulking, drive friction, sensor lag) on the WK-55 with the shipped
``ore`` as nominal material, trains the three kinds with `hpinn.train.fit` on the recorded
split, and prints, against the clean truth of the test cycles, the hoist and crowd RMSE, the
ratios HPINN/analytical and HPINN/LSTM, and the latent R² (mean per cycle). All runs side by
side in one process; the machine may be loaded (figures are ratios of one run).

The row ``hpinn+drives`` is the HPINN with its learned drive friction and sensor lag
(``HPINNConfig(drive_friction=True, sensor_lag=True)``, `hpinn.models._drives`); its learned
F_c, μ, b and τ per drive are printed; ``hpinn+drives+material`` (not in the default rows) adds
``learn_material=True``; ``hpinn+drives+cut`` reads the F_n network from the cut only
(``normal_inputs="cut"``); a row ending in ``+id`` (``hpinn+drives+id``,
``hpinn+drives+cut+id``, ``analytical+id``) trains on the shovel identified from the training
cycles' samples out of the pile (``TrainConfig(identify=True)``); ``hpinn+drives+cut+oop``
weights the samples out of the pile by ``--out-of-pile-weight`` in J_d
(``HPINNConfig.out_of_pile_weight``); ``hpinn+drives+cut+prior`` adds the swept-volume
loaded-mass prior of weight ``--loaded-mass-prior`` (``HPINNConfig.loaded_mass_prior``);
``hpinn+drives+cut+prior+oop`` both; ``hpinn+drives+cut+prior+oop+ftc`` adds the learned
correction of the McKyes F_t, F̃_t = (1 + b tanh z) F_t with b = ``--tangential-correction``
and its prior's weight ``--tangential-correction-prior``
(``HPINNConfig.tangential_correction``, `hpinn.models._tangential_correction`).
``--friction-speed`` sets v_s of the learned friction of every HPINN row (the default is
``HPINNConfig``'s 0.02 m/s; `benchmarks/field_identification.py` picks v_s from the data).
``--kinds`` picks the rows (default: the four above). The ``+id`` rows identify with the
rigid body alone unless ``--identify-drive-friction`` / ``--identify-sensor-lag τ`` add the
friction columns and a given lag (``TrainConfig.identification``). ``--selection``,
``--selection-smoothing``, ``--min-epochs``, ``--lr-schedule``, ``--batch-size`` and
``--weight-average-epochs`` are the `TrainConfig` fields of every trained row (docs/model.md,
"Model selection"); each row prints its best (saved) epoch.
``--normal-law lip-bearing`` simulates the field data with the second hidden F_n law
(`hpinn.simulate.families`, not proportional to F_t).
``--no-material-effects`` (a diagnostic) switches off the material variation along the face
and the fragments, keeping friction, lag and the fill law: the McKyes F_t is then exact.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch

from hpinn.evaluate.report import evaluate_model
from hpinn.models import HPINNConfig
from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.identify import IdentificationConfig
from hpinn.simulate import SimulationConfig, simulate
from hpinn.simulate.field import FieldEffects
from hpinn.train import Callback, LoopState, Progress, TrainConfig, fit, split_cycles


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--noise", type=float, default=0.10)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--patience", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch-size", type=int, default=32, help="TrainConfig.batch_size")
    ap.add_argument("--lr", type=float, default=1e-3, help="TrainConfig.learning_rate")
    ap.add_argument("--hpinn-options", type=json.loads, default={},
                    help="JSON object of HPINNConfig fields set on every HPINN row, e.g. "
                    "'{\"eta\": 3}' (a screening aid)")  # fmt: skip
    ap.add_argument("--lr-schedule", choices=("constant", "cosine", "step"), default="constant",
                    help="TrainConfig.lr_schedule (cosine: decay over --epochs; step: the "
                    "last --lr-step-epochs at --min-lr-fraction of --lr)")  # fmt: skip
    ap.add_argument("--min-lr-fraction", type=float, default=0.05,
                    help="TrainConfig.min_lr_fraction")  # fmt: skip
    ap.add_argument("--lr-step-epochs", type=int, default=10, help="TrainConfig.lr_step_epochs")
    ap.add_argument("--weight-average-epochs", type=float, default=0.0,
                    help="TrainConfig.weight_average_epochs (0: off)")  # fmt: skip
    ap.add_argument("--selection", choices=("motor", "sensed"), default="motor",
                    help="TrainConfig.selection of every row")  # fmt: skip
    ap.add_argument("--selection-smoothing", type=float, default=0.0,
                    help="TrainConfig.selection_smoothing (s) of every row")  # fmt: skip
    ap.add_argument("--min-epochs", type=int, default=0, help="TrainConfig.min_epochs")
    ap.add_argument("--trace", type=int, default=0,
                    help="every N epochs print the test cycles' clean hoist RMSE and F_n "
                    "R² (a diagnostic; never used for selection; 0: off)")  # fmt: skip
    ap.add_argument("--identify-drive-friction", action="store_true",
                    help="the +id rows identify with drive friction columns")  # fmt: skip
    ap.add_argument("--identify-sensor-lag", type=float, default=0.0,
                    help="the +id rows identify with this given sensor lag (s)")  # fmt: skip
    ap.add_argument("--seed", type=int, default=0, help="training seed (the data's is 0)")
    ap.add_argument("--classic", action="store_true", help="the classic scenario instead")
    ap.add_argument("--out", type=Path, default=Path("/tmp/field-cmp"))
    ap.add_argument("--kinds", default="analytical,lstm,hpinn,hpinn+drives")
    ap.add_argument("--out-of-pile-weight", type=float, default=5.0,
                    help="w_o of the row hpinn+drives+cut+oop")  # fmt: skip
    ap.add_argument("--loaded-mass-prior", type=float, default=1.0,
                    help="ε of the row hpinn+drives+cut+prior")  # fmt: skip
    ap.add_argument("--tangential-correction", type=float, default=0.5,
                    help="b of the row hpinn+drives+cut+prior+oop+ftc")  # fmt: skip
    ap.add_argument("--tangential-correction-prior", type=float, default=0.0,
                    help="prior weight of the F_t correction of the +ftc row")  # fmt: skip
    ap.add_argument("--friction-speed", type=float, default=None,
                    help="v_s (m/s) of every HPINN row's drive friction")  # fmt: skip
    ap.add_argument("--no-material-effects", action="store_true",
                    help="field scenario without the material variation and fragments")  # fmt: skip
    ap.add_argument("--normal-law", default="fill-compaction",
                    help="the simulator's hidden F_n law (SimulationConfig.normal_law): "
                    "fill-compaction (default) or lip-bearing")  # fmt: skip
    args = ap.parse_args()
    effects = FieldEffects()
    if args.no_material_effects:
        off = {"density_level": 0.0, "density_wave": 0.0, "cohesion_level": 0.0,
               "cohesion_wave": 0.0, "boulders": 0}  # fmt: skip
        effects = dataclasses.replace(effects, **off)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        sim = simulate(SimulationConfig(
            shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=args.cycles,
            noise=args.noise, seed=0, field=None if args.classic else effects,
            normal_law=args.normal_law,
        ))  # fmt: skip
    data = sim.dataset
    rows: dict[str, dict[str, float | None]] = {}
    drives = HPINNConfig(drive_friction=True, sensor_lag=True, **args.hpinn_options)
    if args.friction_speed is not None:
        drives = dataclasses.replace(drives, friction_speed=args.friction_speed)
    with_material = dataclasses.replace(drives, learn_material=True)
    cut = dataclasses.replace(drives, normal_inputs="cut")
    variants = {"hpinn+drives": drives, "hpinn+drives+material": with_material,
                "hpinn+drives+cut": cut, "hpinn+drives+id": drives,
                "hpinn+drives+cut+id": cut,
                "hpinn+drives+cut+oop": dataclasses.replace(
                    cut, out_of_pile_weight=args.out_of_pile_weight),
                "hpinn+drives+cut+prior": dataclasses.replace(
                    cut, loaded_mass_prior=args.loaded_mass_prior),
                "hpinn+drives+cut+prior+oop": dataclasses.replace(
                    cut, loaded_mass_prior=args.loaded_mass_prior,
                    out_of_pile_weight=args.out_of_pile_weight),
                "hpinn+drives+cut+prior+oop+ftc": dataclasses.replace(
                    cut, loaded_mass_prior=args.loaded_mass_prior,
                    out_of_pile_weight=args.out_of_pile_weight,
                    tangential_correction=args.tangential_correction,
                    tangential_correction_prior=args.tangential_correction_prior)}  # fmt: skip
    for name in list(variants):  # every row also with the identified shovel: ROW+id
        variants.setdefault(f"{name}+id", variants[name])
    identification = None
    if args.identify_drive_friction or args.identify_sensor_lag > 0:
        identification = IdentificationConfig(drive_friction=args.identify_drive_friction,
                                              sensor_lag=args.identify_sensor_lag)  # fmt: skip
    for row in args.kinds.split(","):
        kind = "hpinn" if row in variants else row.removesuffix("+id")
        t0 = time.perf_counter()
        cfg = TrainConfig(model_kind=kind, epochs=args.epochs, patience=args.patience,
                          threads=args.threads, seed=args.seed, identify=row.endswith("+id"),
                          model=variants.get(row), batch_size=args.batch_size,
                          learning_rate=args.lr,
                          lr_schedule=args.lr_schedule,
                          min_lr_fraction=args.min_lr_fraction,
                          lr_step_epochs=args.lr_step_epochs,
                          weight_average_epochs=args.weight_average_epochs,
                          selection=args.selection,
                          selection_smoothing=args.selection_smoothing,
                          min_epochs=args.min_epochs,
                          identification=identification if row.endswith("+id") else None,
                          )  # fmt: skip
        trace = _Trace(row, args.trace, data, split_cycles(data, cfg)[2])
        result = fit(cfg, data, args.out / row, progress=_progress(row), callbacks=[trace])
        clean = result.metrics["test"]["metrics"]["clean"]
        noisy = result.metrics["test"]["metrics"]["noisy"]

        def get(block: dict[str, dict[str, float | None]], ch: str, m: str) -> float | None:
            return block.get(ch, {}).get(m)

        rows[row] = {
            "hoist_rmse": get(clean, "hoist_force", "rmse"),
            "crowd_rmse": get(clean, "crowd_force", "rmse"),
            "hoist_r2": get(clean, "hoist_force", "r2"),
            "crowd_r2": get(clean, "crowd_force", "r2"),
            "F_n_r2": get(noisy, "normal_resistance", "r2"),
            "F_t_r2": get(noisy, "tangential_resistance", "r2"),
            "m_t_r2": get(noisy, "loaded_mass", "r2"),
            "epochs": result.epochs_run,
            "best_epoch": result.best_epoch,
            "still_improving": result.still_improving,
            "train_s": time.perf_counter() - t0,
        }
        if trace.points:
            rows[row]["trace"] = trace.points  # type: ignore[assignment]
        if row in variants:
            rows[row].update(_drive_parameters(result.checkpoint_path))
        print(row, json.dumps(rows[row]), flush=True)
    ratios = {}
    for name in ("hpinn", *variants):
        for base in ("analytical", "lstm"):
            if name not in rows or base not in rows:
                continue
            for ch in ("hoist_rmse", "crowd_rmse"):
                hv, bv = rows[name][ch], rows[base][ch]
                if hv is not None and bv is not None:
                    ratios[f"{ch} {name}/{base}"] = hv / bv
    name = "classic" if args.classic else "field"
    name += "-without-material-effects" if args.no_material_effects and not args.classic else ""
    print(json.dumps({"scenario": name, "noise": args.noise, "cycles": args.cycles,
                      "rows": rows, "ratios": ratios}, indent=1))  # fmt: skip


class _Trace(Callback):
    """``--trace N``: every N epochs, the test cycles' clean hoist RMSE (kN) and F_n R² of the
    weights as they are (the averaged ones under weight averaging), printed on stderr. A
    diagnostic of the trajectory with the truth; the run's selection never sees it."""

    def __init__(self, row: str, every: int, data: Any, test_ids: tuple[str, ...]) -> None:
        self.row, self.every = row, every
        self.points: list[list[float | None]] = []
        self.batch = data.to_batch(test_ids) if every > 0 and test_ids else None

    def on_epoch_end(self, state: LoopState) -> None:
        if self.batch is None or state.epoch % self.every:
            return
        held = state.averaging.applied(state.model) if state.averaging else nullcontext()
        with held:
            report = evaluate_model(state.model, self.batch).to_dict()["metrics"]
        state.model.train()
        hoist = report["clean"]["hoist_force"]["rmse"] / 1e3
        f_n = report["noisy"].get("normal_resistance", {}).get("r2")
        point = [state.epoch, round(hoist, 2), None if f_n is None else round(f_n, 4),
                 round(state.validation["score"], 6)]  # fmt: skip
        self.points.append(point)
        print(f"{self.row} trace epoch {point[0]}: hoist {point[1]} kN, F_n R² {point[2]}, "
              f"score {point[3]}", file=sys.stderr, flush=True)  # fmt: skip


def _progress(row: str) -> Callable[[Progress], None]:
    """One line per epoch on stderr (the run's pace and its validation score)."""

    def report(p: Progress) -> None:
        print(f"{row} epoch {p.epoch}/{p.epochs} score {p.validation['score']:.5f} "
              f"best {p.best_epoch} {p.epoch_s:.1f}s", file=sys.stderr, flush=True)  # fmt: skip

    return report


def _drive_parameters(checkpoint: Path) -> dict[str, float | None]:
    """The learned F_c (kN), μ, b (kN·s/m) and τ (s) per drive of a checkpoint."""
    from hpinn.checkpoint import load_checkpoint

    model = load_checkpoint(checkpoint).model
    with torch.no_grad():
        p = model.drives.parameters_si(model.norm_force_scale)
    out: dict[str, float | None] = {}
    for i, drive in enumerate(("hoist", "crowd")):
        named = (("F_c_kN", p.coulomb, 1e3), ("mu", p.load, 1.0),
                 ("b_kNs_per_m", p.viscous, 1e3), ("tau_s", p.lag, 1.0))  # fmt: skip
        for name, value, unit in named:
            out[f"{drive}_{name}"] = None if value is None else float(value[i]) / unit
    return out


if __name__ == "__main__":
    main()
