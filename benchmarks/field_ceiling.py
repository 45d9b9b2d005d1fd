"""How high can a latent F_n estimate from the motion go on the ``field`` scenario?

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/field_ceiling.py --cycles 300

The models predict F_t, F_n and m_t from the motion (and the depth) alone; the field
scenario's material varies along the face with a per-cycle level and phase and fragments at
random places (`hpinn.simulate.field`), which the motion does not carry. This diagnostic
(no training) puts numbers on that limit on the test cycles of the default split (WK-55,
nominal ``ore``, data seed 0, as `benchmarks/field_comparison.py`), against the truth:

* F_t R² of the nominal McKyes force, and of c × it (a constant correction, c = 1.05, 1.1);
* F_n R² of oracles that know the hidden law's form F_n = F_t (a_0 + a_f m_t/K₁) + K₂ χ d
  (`hpinn.simulate._hidden`, read here for the diagnostic only; no model imports it) and
  put the nominal McKyes F_t in place of the true one: (a) K₁, K₂ fitted per cycle on the
  truth and the true m_t (the best any F_t-from-the-motion model could do with a perfect
  load and law); (b) one K₁, K₂ for all cycles (the median of (a)); (c) (b) with the
  swept-volume mass of the nominal material at fill efficiency 0.85 instead of the true m_t;
  (d) (b) with the true F_t (what the material variation costs).
"""

from __future__ import annotations

import argparse
import json
import warnings

import torch

from hpinn.evaluate.metrics import channel_metrics
from hpinn.physics import dynamics, soil
from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.loading import loaded_mass
from hpinn.simulate import SimulationConfig, _hidden, simulate
from hpinn.simulate.field import FieldEffects
from hpinn.train import TrainConfig
from hpinn.train.loop import split_cycles


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--noise", type=float, default=0.10)
    args = ap.parse_args()
    shovel, material = load_shovel("wk55"), load_material("ore")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        data = simulate(SimulationConfig(
            shovel=shovel, material=material, n_cycles=args.cycles, noise=args.noise, seed=0,
            field=FieldEffects(),
        )).dataset  # fmt: skip
    _, _, test_ids = split_cycles(data, TrainConfig())
    b = data.to_batch(test_ids, dtype=torch.float64)
    assert b.tangential_resistance is not None and b.normal_resistance is not None
    assert b.loaded_mass is not None
    masses = dynamics.ShovelMasses.from_config(shovel)
    terms = dynamics.motion_terms(b.q, b.qd, b.qdd, masses, (shovel.sheave_x, shovel.sheave_y))
    nominal = soil.mckyes_total(b.depth, terms.speed, material, shovel.dipper_width,
                                gravity=shovel.gravity)  # fmt: skip
    f_t, f_n, m_t, mask = b.tangential_resistance, b.normal_resistance, b.loaded_mass, b.mask
    dt = float(b.dt[0])
    unit = _hidden.normal_resistance(  # χ ω g L_d d a_χ with γ = 1: the compaction column
        torch.zeros_like(f_t), b.depth, torch.zeros_like(m_t), dt=dt, density=1.0, capacity=1.0,
        dipper_width=shovel.dipper_width, dipper_length=shovel.dipper_length,
        gravity=shovel.gravity,
    )  # fmt: skip
    a0 = _hidden.A_0
    design = torch.stack([f_t * m_t, unit], -1) * mask.unsqueeze(-1)
    coef = torch.linalg.lstsq(design, ((f_n - a0 * f_t) * mask).unsqueeze(-1)).solution
    median = coef.median(0, keepdim=True).values
    swept = loaded_mass(torch.where(mask, b.depth, 0.0), terms.speed, dt,
                        width=shovel.dipper_width, density=0.85 * material.density,
                        capacity=shovel.dipper_capacity / 0.85).mass  # fmt: skip

    def oracle(tangential: torch.Tensor, mass: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        return a0 * tangential + (torch.stack([tangential * mass, unit], -1) @ k).squeeze(-1)

    def r2(pred: torch.Tensor, truth: torch.Tensor) -> float | None:
        return channel_metrics(pred, truth, mask).r2

    out = {
        "F_t R2, nominal McKyes": r2(nominal, f_t),
        "F_t R2, 1.05 x nominal": r2(1.05 * nominal, f_t),
        "F_t R2, 1.10 x nominal": r2(1.10 * nominal, f_t),
        "F_n R2 (a) nominal F_t, per-cycle law, true m_t": r2(oracle(nominal, m_t, coef), f_n),
        "F_n R2 (b) nominal F_t, one law, true m_t": r2(oracle(nominal, m_t, median), f_n),
        "F_n R2 (c) nominal F_t, one law, swept m_t": r2(oracle(nominal, swept, median), f_n),
        "F_n R2 (d) true F_t, one law, true m_t": r2(oracle(f_t, m_t, median), f_n),
        "m_t R2, swept volume at e = 0.85": r2(swept, m_t),
        "test_cycles": len(test_ids),
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
