"""In-process inference latency of a checkpoint (hpinn.inference.Predictor).

Prints p50/p99 wall time of ``Predictor.predict`` for one 120-step window and for a batch of
256 windows (the service's targets: ≤ 5 ms and ≤ 250 ms), float32 on the CPU. The windows are
cut from simulated WK-55 cycles (derivatives given, as the service's clients may send them,
and also without derivatives: they are then computed by central differences).

    .venv/bin/python benchmarks/bench_inference.py [--checkpoint DIR] [--threads N]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from hpinn.checkpoint import default_checkpoint_path
from hpinn.inference import Predictor, WindowInput


def _windows(n: int, steps: int, derivatives: bool) -> list[WindowInput]:
    from hpinn.physics.config import load_material, load_shovel
    from hpinn.simulate.simulator import SimulationConfig, simulate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        ds = simulate(
            SimulationConfig(shovel=load_shovel("wk55"), material=load_material("ore"),
                             n_cycles=16, seed=7, duration=steps * 0.1 - 0.1)
        ).dataset  # fmt: skip
    cycles = list(ds.cycles())
    out = []
    for i in range(n):
        c = cycles[i % len(cycles)]
        extra = {}
        if derivatives:
            extra = {k: np.asarray(c[k]) for k in ("psi_dot", "r_dot", "psi_ddot", "r_ddot")}
        out.append(
            WindowInput(psi=np.asarray(c["psi"]), r=np.asarray(c["r"]),
                        depth=np.asarray(c["depth"]), dt=c.dt, **extra)
        )  # fmt: skip
    return out


def _time(pred: Predictor, windows: list[WindowInput], repeats: int) -> tuple[float, float]:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pred.predict(windows)
        samples.append(time.perf_counter() - t0)
    samples.sort()
    p99 = samples[min(len(samples) - 1, round(0.99 * (len(samples) - 1)))]
    return statistics.median(samples) * 1e3, p99 * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=default_checkpoint_path())
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=100)
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    pred = Predictor.from_checkpoint(args.checkpoint)
    pred.warmup(steps=args.steps)
    print(f"checkpoint {args.checkpoint} ({pred.kind}), torch threads {torch.get_num_threads()}")
    for derivatives in (True, False):
        one = _windows(1, args.steps, derivatives)
        many = _windows(256, args.steps, derivatives)
        p50_1, p99_1 = _time(pred, one, args.repeats)
        p50_b, p99_b = _time(pred, many, max(5, args.repeats // 10))
        label = "derivatives given" if derivatives else "derivatives computed"
        print(f"{label:>22}: 1 x {args.steps} steps   p50 {p50_1:7.2f} ms  p99 {p99_1:7.2f} ms"
              f"  (target <= 5 ms)")  # fmt: skip
        print(f"{'':>22}  256 x {args.steps} steps p50 {p50_b:7.2f} ms  p99 {p99_b:7.2f} ms"
              f"  (target <= 250 ms)")  # fmt: skip


if __name__ == "__main__":
    main()
