"""In-process inference latency of a checkpoint (hpinn.inference.Predictor).

Prints p50/p99 wall time of ``Predictor.predict`` for one 120-step window and for a batch of
256 windows (the service's targets: ≤ 5 ms and ≤ 250 ms), float32 on the CPU. The windows are
cut from simulated WK-55 cycles (derivatives given, as the service's clients may send them,
and also without derivatives: they are then computed by central differences).

    .venv/bin/python benchmarks/bench_inference.py [--checkpoint DIR] [--threads N]
        [--steps 120] [--batch 256]

``--steps 4096 --batch 0`` times one long window (the linear-cost target: per sample at most
1.5 × a 120-step window's). ``PYTHONPATH`` picks the code measured (e.g. another checkout).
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
    parser.add_argument("--batch", type=int, default=256, help="windows of the batch row (0: none)")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    pred = Predictor.from_checkpoint(args.checkpoint)
    pred.warmup(steps=args.steps)
    print(f"checkpoint {args.checkpoint} ({pred.kind}), torch threads {torch.get_num_threads()}")
    for derivatives in (True, False):
        one = _windows(1, args.steps, derivatives)
        p50_1, p99_1 = _time(pred, one, args.repeats)
        label = "derivatives given" if derivatives else "derivatives computed"
        print(f"{label:>22}: 1 x {args.steps} steps   p50 {p50_1:7.2f} ms  p99 {p99_1:7.2f} ms"
              f"  ({p50_1 / args.steps * 1e3:.1f} µs per sample)")  # fmt: skip
        if args.batch:
            many = _windows(args.batch, args.steps, derivatives)
            p50_b, p99_b = _time(pred, many, max(5, args.repeats // 10))
            print(f"{'':>22}  {args.batch} x {args.steps} steps p50 {p50_b:7.2f} ms  p99 "
                  f"{p99_b:7.2f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
