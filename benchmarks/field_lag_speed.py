"""How long the identification's lag of its regressor columns takes (no training).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/field_lag_speed.py

`hpinn.physics.identify` lags every force-space regressor column along its cycle with the
library's exact first-order filter (`hpinn.physics.sensor.first_order_lag`) once per cost
evaluation of the sheave search: 216 training cycles of the field benchmark, about 250
samples each, 4 mass columns and 12 friction columns. Times, one torch thread, float64, the
median of ``--repeat`` calls, three ways on the same random columns:

* ``shared``: the filter as the identification calls it (one τ, no gradient: one power matrix);
* ``per-channel``: the same call with τ requiring a gradient, which takes the general path
  (one power matrix per sequence and channel, as the models' learned lags need);
* ``loop``: the backward-Euler loop identify.py had before (y_k = y_{k−1} + a(x_k − y_{k−1})),
  a different filter, for the speed only.

It also prints the largest difference between ``shared`` and ``per-channel`` (the same filter).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import torch

from hpinn.physics.sensor import first_order_lag


def _loop(x: torch.Tensor, gain: torch.Tensor) -> torch.Tensor:
    a = gain.reshape(-1, *([1] * (x.ndim - 2)))
    steps = [x[:, 0]]
    for k in range(1, x.shape[1]):
        steps.append(steps[-1] + a * (x[:, k] - steps[-1]))
    return torch.stack(steps, 1)


def _median_ms(fn: Callable[[], torch.Tensor], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=216)
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--tau", type=float, default=0.2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    dt = torch.full((args.cycles,), 0.1, dtype=torch.float64)
    tau_grad = torch.tensor(args.tau, dtype=torch.float64, requires_grad=True)
    out: dict[str, dict[str, float]] = {}
    for columns in (4, 12):
        x = torch.randn(args.cycles, args.steps, columns, generator=gen, dtype=torch.float64)
        shared = first_order_lag(x, args.tau, dt)
        general = first_order_lag(x, tau_grad, dt).detach()
        calls: dict[str, Callable[[], torch.Tensor]] = {
            "shared_ms": lambda x=x: first_order_lag(x, args.tau, dt),
            "per_channel_ms": lambda x=x: first_order_lag(x, tau_grad, dt),
            "loop_ms": lambda x=x: _loop(x, dt / (args.tau + dt)),
        }
        row = {name: _median_ms(call, args.repeat) for name, call in calls.items()}
        row["max_difference"] = float((shared - general).abs().max())
        out[f"{columns} columns"] = row
        print(f"{columns} columns", json.dumps(out[f"{columns} columns"]), flush=True)


if __name__ == "__main__":
    main()
