"""Precision of `hpinn.physics.identify.identify_shovel` over data seeds and noise levels.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/identify_precision.py [--seeds 4]

For each noise level and data seed: 200 WK-55 cycles simulated with the robustness study's
true material, the training cycles of a default `hpinn.train` run (144), identification with
uniform weights and with the default weights for noise proportional to the force
(`IdentificationConfig.relative_noise`); prints the error of every identified number against
the truth (masses in %, sheave in m) and the mean absolute error per setting.
"""

from __future__ import annotations

import argparse
import warnings

import torch

from hpinn.physics.config import load_shovel
from hpinn.physics.identify import IdentificationConfig, identify_shovel
from hpinn.simulate import SimulationConfig, simulate
from hpinn.study.robustness import TRUE_MATERIAL
from hpinn.train import TrainConfig, split_cycles


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.10])
    args = parser.parse_args()
    warnings.simplefilter("ignore", DeprecationWarning)
    truth = load_shovel("wk55")
    for noise in args.noise:
        errors: dict[bool, list[list[float]]] = {False: [], True: []}
        for seed in range(args.seeds):
            data = simulate(SimulationConfig(shovel=truth, material=TRUE_MATERIAL, n_cycles=200,
                                             noise=noise, seed=seed)).dataset  # fmt: skip
            train, _, _ = split_cycles(data, TrainConfig())
            batch = data.to_batch(train, dtype=torch.float64)
            for relative in (False, True):
                r = identify_shovel(batch, truth, IdentificationConfig(relative_noise=relative))
                s = r.shovel
                row = [
                    100 * (s.handle_mass / truth.handle_mass - 1),
                    100 * (s.dipper_mass / truth.dipper_mass - 1),
                    s.sheave_x - truth.sheave_x,
                ]
                errors[relative].append(row)
                held = ", ".join(p.name for p in r.parameters if not p.identified) or "-"
                print(f"noise {noise:.2f} seed {seed} relative_noise={relative!s:5}: "
                      f"m_b {row[0]:+.2f} %, m_0 {row[1]:+.2f} %, S_x {row[2]:+.3f} m "
                      f"(not identified: {held})")  # fmt: skip
        for relative, rows in errors.items():
            mean = [sum(abs(r[k]) for r in rows) / len(rows) for k in range(3)]
            print(f"noise {noise:.2f} relative_noise={relative!s:5} mean |error|: m_b "
                  f"{mean[0]:.2f} %, m_0 {mean[1]:.2f} %, S_x {mean[2]:.3f} m")  # fmt: skip


if __name__ == "__main__":
    main()
