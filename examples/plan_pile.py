"""Worked example of the trajectory planner (docs/planner.md).

Scores 200 random candidate dig trajectories on a pile with the shipped WK-55 model, prints
the five best, optimises one trajectory by gradient descent through the model, and plots the
candidates, the best random one and the optimised one over the pile.

    OMP_NUM_THREADS=1 python examples/plan_pile.py --out runs/plan_pile.png

The same calls over HTTP: ``POST /v1/trajectories:score`` with the candidates' ``psi``, ``r``
and ``dt``, and ``POST /v1/trajectories:optimize`` with the start, end region and constraints
below (docs/service.md).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from hpinn.checkpoint import default_checkpoint_path
from hpinn.inference import Predictor
from hpinn.physics.config import MaterialConfig, ShovelConfig
from hpinn.planner import ProfileSurface, score_candidates
from hpinn.planner.io import plot_candidates
from hpinn.planner.optimize import (
    OptimizeProblem,
    OptimizeSettings,
    optimize_trajectory,
    random_candidates,
)


def main() -> None:
    parser = argparse.ArgumentParser(description="Score 200 random trajectories, optimise one.")
    parser.add_argument("--out", type=Path, default=Path("runs/plan_pile.png"))
    parser.add_argument("--candidates", type=int, default=200)
    parser.add_argument("--budget", type=float, default=45.0, help="optimiser budget (s)")
    args = parser.parse_args()

    predictor = Predictor.from_checkpoint(default_checkpoint_path())
    shovel = ShovelConfig.from_dict(predictor.manifest.shovel)
    material = MaterialConfig.from_dict(predictor.manifest.material)

    # The bank in the digging plane (frame of the crowd-gear axis O, x toward the bank, y up):
    # floor 11.6 m below O, toe 5.5 m in front, a 4.5 m face at 37°, flat crest.
    floor, toe, height = -11.6, 5.5, 4.5
    crest = toe + height / math.tan(math.radians(37.0))
    pile = ProfileSurface.from_points(
        [0.0, toe, crest, 30.0], [floor, floor, floor + height, floor + height]
    )

    # Start at the toe, end on or just above the crest, 8-16 s, at least 25 t in the dipper.
    problem = OptimizeProblem(
        start=(toe, floor),
        end_x=(crest, crest + 1.0),
        end_y=(floor + height, floor + height + 1.2),
        min_payload=25_000.0,
        max_duration=16.0,
        min_duration=8.0,
        steps=121,
    )
    candidates = random_candidates(problem, args.candidates, shovel, seed=1)
    t0 = time.perf_counter()
    scored = score_candidates(predictor.predict, candidates, pile, shovel=shovel, material=material)
    print(f"scored {len(candidates)} candidates in {time.perf_counter() - t0:.1f} s")
    by_id = {c.id: c for c in scored.candidates}
    print("rank  id           feasible  kJ/t    payload t  fill  energy MJ  violations")
    for k, cid in enumerate(scored.ranking[:5], start=1):
        c = by_id[cid]
        ept = f"{c.energy_per_tonne / 1e3:7.1f}" if c.energy_per_tonne is not None else "    n/a"
        kinds = ",".join(sorted({v.kind for v in c.violations})) or "-"
        print(
            f"{k:4d}  {cid:11s}  {c.feasible!s:8s}  {ept}  {c.payload / 1e3:9.1f}  "
            f"{c.fill:4.2f}  {c.energy / 1e6:9.2f}  {kinds}"
        )

    t0 = time.perf_counter()
    result = optimize_trajectory(
        predictor,
        pile,
        problem,
        OptimizeSettings(starts=6, iterations=200, time_budget_s=args.budget),
        shovel=shovel,
        material=material,
    )
    best = result.best
    print(
        f"optimised in {time.perf_counter() - t0:.1f} s ({result.iterations} iterations, "
        f"stopped by {result.stopped_by}): feasible={best.feasible}, "
        f"{(best.energy_per_tonne or math.nan) / 1e3:.1f} kJ/t, payload {best.payload / 1e3:.1f} t"
    )
    print("parameters:", {k: round(v, 3) for k, v in result.parameters.items()})

    shown = [*scored.candidates, best]
    ranking = [best.id, *scored.ranking]
    path = plot_candidates(
        pile,
        shown,
        ranking,
        args.out,
        best=2,
        others=[by_id[i] for i in scored.ranking[2:60]],
        title="200 random candidates (grey), the best of them and the optimised trajectory",
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
