"""Is the identification biased by the drive friction of the ``field`` scenario?

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/field_identification.py --cycles 300

Simulates the field scenario of `benchmarks/field_comparison.py` (WK-55, nominal ``ore``, data
seed 0) three times — as it is, without the drive friction, and without friction and sensor
lag (every other effect kept, the same seed) — and identifies the shovel from the training
cycles' samples out of the pile exactly as ``TrainConfig(identify=True)`` does
(`hpinn.physics.identify.identify_shovel` on the split `fit` uses). Prints, per variant, the
identified handle and dipper masses and sheave against the simulator's (the shipped WK-55),
and the identified loaded masses of the segments out of the pile against the true m_t there.
The difference between the rows is the bias that the friction (and the lag) put into the
identification; the true numbers are never given to the identification.

Each variant is identified twice: ``rigid body`` (``IdentificationConfig()``, the default:
no friction, no lag) and ``friction + lag`` (``IdentificationConfig(drive_friction=True,
sensor_lag=τ)``, the drive-friction regressors and the sensor's lag τ modelled; τ is the
sensor's time constant, given as known: 0.2 s where the variant has the lag, else 0). The
second also prints the identified friction per drive (F_c kN, μ, b kN·s/m). The regression's
lag is the library's exact first-order filter (`hpinn.physics.sensor.first_order_lag`); the
simulator lags with its backward-Euler step, which the exact filter matches at
τ' = Δt / ln(1 + Δt/τ) (0.247 s for 0.2 s): ``--given-lag 0.247`` gives that τ instead.
``--only-rigid`` skips the second (the first round's table).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import warnings

import torch

from hpinn.physics.config import ShovelConfig, load_material, load_shovel
from hpinn.physics.identify import (
    IdentificationConfig,
    identify_shovel,
    lag_free_depth,
    out_of_pile_segments,
)
from hpinn.simulate import SimulationConfig, simulate
from hpinn.simulate.field import FieldEffects
from hpinn.train import TrainConfig
from hpinn.train.loop import split_cycles
from hpinn.types import SequenceBatch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--noise", type=float, default=0.10)
    ap.add_argument("--only-rigid", action="store_true", help="only the rigid-body regression")
    ap.add_argument("--given-lag", type=float, default=None,
                    help="τ (s) given to the friction + lag regression where the variant "
                    "has a lag (default: the simulator's, 0.2 s)")  # fmt: skip
    args = ap.parse_args()
    shovel = load_shovel("wk55")
    base = FieldEffects()
    variants = {
        "field": base,
        "field without friction": dataclasses.replace(
            base, friction_coulomb=0.0, friction_load=0.0
        ),
        "field without friction and lag": dataclasses.replace(
            base, friction_coulomb=0.0, friction_load=0.0, sensor_lag=0.0
        ),
    }
    out: dict[str, dict[str, float | int | bool | str]] = {}
    for name, effects in variants.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            data = simulate(SimulationConfig(
                shovel=shovel, material=load_material("ore"), n_cycles=args.cycles,
                noise=args.noise, seed=0, field=effects,
            )).dataset  # fmt: skip
        train_ids, _, _ = split_cycles(data, TrainConfig())
        batch = data.to_batch(train_ids, dtype=torch.float64)
        configs = {"rigid body": IdentificationConfig()}
        if not args.only_rigid:
            given = effects.sensor_lag
            if args.given_lag is not None and given > 0:
                given = args.given_lag
            configs["friction + lag"] = IdentificationConfig(drive_friction=True, sensor_lag=given)
        for how, cfg in configs.items():
            out[f"{name}, {how}"] = _row(batch, shovel, cfg)
            print(f"{name}, {how}", json.dumps(out[f"{name}, {how}"]), flush=True)


def _row(
    batch: SequenceBatch, shovel: ShovelConfig, cfg: IdentificationConfig
) -> dict[str, float | int | bool | str]:
    """The identified numbers of one identification against the simulator's."""
    res = identify_shovel(batch, shovel, cfg)
    depth = lag_free_depth(batch.depth, batch.dt, cfg)  # the segments it used
    seg = out_of_pile_segments(depth, batch.mask, min_samples=cfg.min_segment_samples)
    assert batch.loaded_mass is not None
    true_mt = torch.stack([batch.loaded_mass[seg.label == k].mean()
                           for k in range(1, seg.loaded + 1)])  # fmt: skip
    row: dict[str, float | int | bool | str] = {p.name: p.value for p in res.parameters}
    row |= {f"{p.name}_identified": p.identified for p in res.parameters}
    row |= {f"true_{k}": float(getattr(shovel, k))
            for k in ("handle_mass", "dipper_mass", "sheave_x", "sheave_y")}  # fmt: skip
    if len(res.loaded_masses) == len(true_mt):
        err = res.loaded_masses - true_mt
        row |= {"loaded_mass_mean_kg": float(res.loaded_masses.mean()),
                "true_loaded_mass_mean_kg": float(true_mt.mean()),
                "loaded_mass_bias_kg": float(err.mean())}  # fmt: skip
    row |= {"relative_residual": res.relative_residual, "well_posed": res.well_posed,
            "empty_samples": res.empty_samples, "loaded_samples": res.loaded_samples,
            "problems": "; ".join(res.problems)}  # fmt: skip
    if res.friction is not None:
        f = res.friction
        for i, drive in enumerate(("hoist", "crowd")):
            row |= {f"{drive}_F_c_kN": f.coulomb[i] / 1e3, f"{drive}_mu": f.load[i],
                    f"{drive}_b_kNs_per_m": f.viscous[i] / 1e3}  # fmt: skip
    return row


if __name__ == "__main__":
    main()
