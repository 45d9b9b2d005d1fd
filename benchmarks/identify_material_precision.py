"""Precision of `hpinn.physics.identify_material.identify_material` over data seeds and noise.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/identify_material_precision.py [--seeds 2]

For each noise level and data seed: 200 WK-55 cycles simulated with the robustness study's true
material (`face-true`: γ 2000 kg/m³, c 4000 Pa, φ 38°), the training cycles of a default
`hpinn.train` run (144), the file believing the shipped `ore` (1800 / 7000 / 35°); the material
identified with the TRUE rigid body and with the rigid body identified from the same cycles
(`identify_shovel`, believed masses ×1.1 and S_x +0.3 m). Prints γ, c, φ with their standard
errors, the error against the truth, correlation(γ, c), the condition number, m_0's error and
which numbers were identified.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from dataclasses import replace

import torch

from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.identify import identify_shovel
from hpinn.physics.identify_material import identify_material
from hpinn.simulate import SimulationConfig, simulate
from hpinn.study.robustness import TRUE_MATERIAL
from hpinn.train import TrainConfig, split_cycles


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.10])
    args = parser.parse_args()
    warnings.simplefilter("ignore", DeprecationWarning)
    truth, ore = load_shovel("wk55"), load_material("ore")
    wrong = replace(truth, handle_mass=truth.handle_mass * 1.1,
                    dipper_mass=truth.dipper_mass * 1.1, sheave_x=truth.sheave_x + 0.3)  # fmt: skip
    print(
        "noise seed rigid-body  m_0 err  γ (± se, err)            c (± se, err)"
        "              φ° (± se, err)        corr  cond  identified"
    )
    for noise in args.noise:
        for seed in range(args.seeds):
            data = simulate(SimulationConfig(shovel=truth, material=TRUE_MATERIAL, n_cycles=200,
                                             noise=noise, seed=seed)).dataset  # fmt: skip
            train, _, _ = split_cycles(data, TrainConfig())
            batch = data.to_batch(train, dtype=torch.float64)
            identified = identify_shovel(batch, wrong).shovel
            for label, shovel in (("true", truth), ("identified", identified)):
                t0 = time.perf_counter()
                r = identify_material(batch, shovel, ore)
                g, c, f = (r.parameter(n) for n in ("density", "cohesion", "internal_friction"))
                m0 = (shovel.dipper_mass / truth.dipper_mass - 1) * 100
                d = math.degrees
                ok = ",".join(p.name[:4] for p in r.parameters if p.identified)
                print(f"{noise:4.2f} {seed:3d}  {label:<10} {m0:+6.2f} %  "
                      f"{g.value:7.1f} (±{g.standard_error:5.1f}, {g.value / 2000 - 1:+6.2%})  "
                      f"{c.value:7.0f} (±{c.standard_error:4.0f}, {c.value / 4000 - 1:+6.1%})  "
                      f"{d(f.value):5.2f} (±{d(f.standard_error):4.2f}, "
                      f"{d(f.value - TRUE_MATERIAL.internal_friction):+5.2f})  "
                      f"{r.correlation:+.2f} {r.condition_number:5.1f}  {ok}  "
                      f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip


if __name__ == "__main__":
    main()
