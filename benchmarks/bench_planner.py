"""The trajectory planner: :score against :batch, and the optimiser against random candidates.

Part 1 (speed): ``--candidates`` (1000) simulated WK-55 dig cycles of ``--steps`` (120)
samples, scored by ``POST /v1/trajectories:score`` (joint space psi, r, dt: the service computes
depth, derivatives, loads, energy, violations and the ranking, and stores the call) and predicted
by ``POST /v1/predictions:batch`` on the same windows (psi, r, the depth :score computes, dt:
the service differentiates, predicts, checks drive limits and stores every window). The two
requests alternate ``--repeats`` times; printed: the median wall time of each, the ratio of the
medians and the median of the paired ratios (robust to other load on a shared machine).

Part 2 (acceptance): on three piles (a plain bank, a bank with an undulating face, and a
heightmap scan sampled at a swing of 0.4 rad) ``--random`` (500) random members of the
optimiser's family (sixth-order polynomial tip paths of Eq. 16 from the toe to an end region,
:func:`hpinn.planner.optimize.random_candidates`) are scored by ``:score``; then
``POST /v1/trajectories:optimize`` runs with a ``--budget`` (55 s) time budget. Printed per
pile: the best and the median energy per tonne of the random candidates that are feasible and
carry the minimum payload, and the optimised trajectory's, its feasibility and wall time.

The app runs in this process through Starlette's TestClient (no sockets) on a temporary SQLite
database with authentication on and the shipped checkpoint.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_planner.py
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hpinn.checkpoint import default_checkpoint_path
from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.kinematics import tip_position
from hpinn.planner import HeightmapSurface, ProfileSurface, Surface, dig_depth
from hpinn.planner.optimize import OptimizeProblem, random_candidates

BOOTSTRAP_KEY = "hpinn_benchkey_" + "p" * 40
FLOOR = -11.6


def bank(toe: float, height: float, angle_deg: float, bumps: float = 0.0) -> dict[str, Any]:
    """A profile: floor, the face from the toe at the angle of repose (with optional bumps of
    amplitude ``bumps`` m), a flat crest."""
    crest = toe + height / math.tan(math.radians(angle_deg))
    xs = np.concatenate([[0.0], np.linspace(toe, crest, 25), [crest + 20.0]])
    ys = FLOOR + np.clip((xs - toe) * math.tan(math.radians(angle_deg)), 0.0, height)
    ys = ys + bumps * np.sin(2 * math.pi * (xs - toe) / 1.7) * (xs > toe) * (xs < crest)
    return {"x": xs.tolist(), "y": ys.tolist(), "crest": (crest, FLOOR + height), "toe": toe}


def heightmap(toe: float, height: float, angle_deg: float, swing: float) -> dict[str, Any]:
    """A scan of a straight bank whose profile along the digging plane at ``swing`` is
    :func:`bank`'s (the bank's face runs perpendicular to that plane)."""
    b = bank(toe, height, angle_deg)
    xs = np.arange(-2.0, 32.0, 0.25)
    zs = np.arange(-16.0, 16.0, 0.25)
    along = xs[:, None] * math.cos(swing) + zs[None, :] * math.sin(swing)
    heights = np.interp(along, b["x"], b["y"])
    grid = {"x0": -2.0, "z0": -16.0, "dx": 0.25, "dz": 0.25, "heights": heights.tolist()}
    return {"pile": {"heightmap": grid, "swing": swing}, "crest": b["crest"], "toe": toe}


def _surface(pile: dict[str, Any]) -> Surface:
    if "heightmap" in pile:
        h = pile["heightmap"]
        return HeightmapSurface.from_grid(
            x0=h["x0"],
            z0=h["z0"],
            dx=h["dx"],
            dz=h["dz"],
            heights=h["heights"],
            swing=pile["swing"],
        )
    return ProfileSurface.from_points(pile["x"], pile["y"])


def _cycles(steps: int, n: int) -> list[tuple[np.ndarray, np.ndarray, float]]:
    from hpinn.simulate.simulator import SimulationConfig, simulate

    config = SimulationConfig(
        shovel=load_shovel("wk55"),
        material=load_material("ore"),
        n_cycles=64,
        seed=11,
        duration=(steps - 1) * 0.1,
    )
    ds = simulate(config).dataset
    cycles = list(ds.cycles())
    out = []
    for i in range(n):
        c = cycles[i % len(cycles)]
        out.append((np.asarray(c["psi"]), np.asarray(c["r"]), float(c.dt)))
    return out


def _speed(client: Any, headers: dict[str, str], args: argparse.Namespace) -> dict[str, Any]:
    shovel = load_shovel("wk55")
    pile = {k: v for k, v in bank(5.5, 4.5, 37.0).items() if k in ("x", "y")}
    surface = _surface(pile)
    cycles = _cycles(args.steps, args.candidates)
    candidates, windows = [], []
    for i, (psi, r, dt) in enumerate(cycles):
        candidates.append({"id": f"c{i}", "dt": dt, "psi": psi.tolist(), "r": r.tolist()})
        tip = tip_position(torch.from_numpy(psi), torch.from_numpy(r), shovel.dipper_length)
        depth = dig_depth(surface, tip[:, 0], tip[:, 1]).numpy()
        windows.append({"psi": psi.tolist(), "r": r.tolist(), "depth": depth.tolist(), "dt": dt})
    score_body = json.dumps({"pile": pile, "candidates": candidates}).encode()
    batch_body = json.dumps({"windows": windows}).encode()

    def post(path: str, body: bytes) -> float:
        t0 = time.perf_counter()
        resp = client.post(path, content=body, headers=headers)
        elapsed = time.perf_counter() - t0
        assert resp.status_code == 200, resp.text[:500]
        return elapsed

    post("/v1/trajectories:score", score_body)  # warm-up
    post("/v1/predictions:batch", batch_body)
    score_s, batch_s = [], []
    for _ in range(args.repeats):
        score_s.append(post("/v1/trajectories:score", score_body))
        batch_s.append(post("/v1/predictions:batch", batch_body))
    ratios = [s / b for s, b in zip(score_s, batch_s, strict=True)]
    return {
        "candidates": args.candidates,
        "steps": args.steps,
        "score_ms": statistics.median(score_s) * 1e3,
        "batch_ms": statistics.median(batch_s) * 1e3,
        "ratio_of_medians": statistics.median(score_s) / statistics.median(batch_s),
        "median_paired_ratio": statistics.median(ratios),
        "score_bytes": len(score_body),
        "batch_bytes": len(batch_body),
    }


def _acceptance(
    client: Any, headers: dict[str, str], args: argparse.Namespace
) -> list[dict[str, Any]]:
    shovel = load_shovel("wk55")
    cases = [
        ("bank 4.5 m at 37°", bank(5.5, 4.5, 37.0)),
        ("bank 4.0 m at 35°, undulating face", bank(5.0, 4.0, 35.0, bumps=0.12)),
        ("heightmap scan, 5.0 m at 40°, swing 0.4 rad", heightmap(6.0, 5.0, 40.0, 0.4)),
    ]
    rows = []
    for label, spec in cases:
        pile = spec["pile"] if "pile" in spec else {"x": spec["x"], "y": spec["y"]}
        crest_x, crest_y = spec["crest"]
        problem = OptimizeProblem(
            start=(spec["toe"], FLOOR),
            end_x=(crest_x, crest_x + 1.0),
            end_y=(crest_y, crest_y + 1.2),
            min_payload=args.min_payload,
            max_duration=16.0,
            min_duration=8.0,
            steps=args.steps,
        )
        randoms = random_candidates(problem, args.random, shovel, seed=args.seed + 1)
        body = {
            "pile": pile,
            "candidates": [
                {
                    "id": c.id,
                    "dt": c.dt,
                    "psi": np.asarray(c.psi).tolist(),
                    "r": np.asarray(c.r).tolist(),
                }
                for c in randoms
            ],
        }
        t0 = time.perf_counter()
        resp = client.post("/v1/trajectories:score", json=body, headers=headers)
        score_s = time.perf_counter() - t0
        assert resp.status_code == 200, resp.text[:500]
        good = [
            c["energy_per_tonne"]
            for c in resp.json()["candidates"]
            if c["feasible"]
            and c["energy_per_tonne"] is not None
            and c["payload"] >= args.min_payload
        ]
        request = {
            "pile": pile,
            "start": {"x": spec["toe"], "y": FLOOR},
            "end": {
                "x_min": crest_x,
                "x_max": crest_x + 1.0,
                "y_min": crest_y,
                "y_max": crest_y + 1.2,
            },
            "constraints": {
                "min_payload": args.min_payload,
                "max_duration": 16.0,
                "min_duration": 8.0,
            },
            "steps": args.steps,
            "starts": args.starts,
            "iterations": 1000,
            "time_budget_s": args.budget,
            "seed": args.seed,
        }
        t0 = time.perf_counter()
        resp = client.post("/v1/trajectories:optimize", json=request, headers=headers)
        opt_s = time.perf_counter() - t0
        assert resp.status_code == 200, resp.text[:500]
        out = resp.json()
        cand = out["candidate"]
        rows.append(
            {
                "pile": label,
                "random_feasible": len(good),
                "random_best": min(good) if good else None,
                "random_median": statistics.median(good) if good else None,
                "optimised": cand["energy_per_tonne"],
                "optimised_feasible": cand["feasible"],
                "optimised_payload": cand["payload"],
                "iterations": out["iterations"],
                "stopped_by": out["stopped_by"],
                "optimise_s": opt_s,
                "score_random_s": score_s,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--candidates", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--random", type=int, default=500)
    parser.add_argument("--starts", type=int, default=6)
    parser.add_argument("--budget", type=float, default=55.0)
    parser.add_argument("--min-payload", type=float, default=25000.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--skip-acceptance", action="store_true")
    args = parser.parse_args()

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from app.core.settings import Settings
    from app.main import create_app

    print(
        f"# bench_planner {time.strftime('%Y-%m-%d %H:%M:%S')} on {platform.node()}: "
        f"{os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(
            data_dir=Path(tmp),
            default_checkpoint=default_checkpoint_path(),
            bootstrap_admin_key=BOOTSTRAP_KEY,  # type: ignore[arg-type]
            job_executor="worker",
            log_level="warning",
            max_body_bytes=64 * 1024 * 1024,
            trajectory_time_budget_s=max(60.0, args.budget),
        )
        headers = {"Authorization": f"Bearer {BOOTSTRAP_KEY}", "content-type": "application/json"}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with TestClient(create_app(settings)) as client:
                if not args.skip_speed:
                    speed = _speed(client, headers, args)
                    print("## :score vs :batch")
                    print(json.dumps(speed, indent=1), flush=True)
                if not args.skip_acceptance:
                    rows = _acceptance(client, headers, args)
                    print(
                        "\n| pile | random feasible | random best (kJ/t) | random median (kJ/t) "
                        "| optimised (kJ/t) | feasible | payload (t) | iterations | wall (s) |"
                    )
                    print("|---|---|---|---|---|---|---|---|---|")
                    for r in rows:

                        def kj(v: float | None) -> str:
                            return "n/a" if v is None else f"{v / 1e3:.1f}"

                        print(
                            f"| {r['pile']} | {r['random_feasible']} | {kj(r['random_best'])} | "
                            f"{kj(r['random_median'])} | {kj(r['optimised'])} | "
                            f"{'yes' if r['optimised_feasible'] else 'no'} | "
                            f"{r['optimised_payload'] / 1e3:.1f} | {r['iterations']} | "
                            f"{r['optimise_s']:.1f} |"
                        )


if __name__ == "__main__":
    main()
