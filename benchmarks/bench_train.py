"""Time per training epoch of the LSTM baseline and the HPINN, side by side.

Simulates a WK-55 dataset (``--cycles``, default 1000 with the recorded 800/200 split),
trains each kind for ``--epochs`` epochs (default 3) on the training cycles and prints the
median epoch time (including the validation pass) and the validation R² reached.
``--rounds N`` trains both kinds N times, alternating LSTM and HPINN, so that a change of the
machine's load hits both alike; the ratio is that of the medians over all rounds' epochs,
and each round's own ratio is printed too. Beside the wall time, the process CPU time per
epoch (between consecutive epoch ends, so from the 2nd epoch on) is printed: on a shared
machine it does not count the time other processes held the core.

    .venv/bin/python benchmarks/bench_train.py [--cycles 1000] [--epochs 3] [--threads 2]
        [--rounds 1]
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import tempfile
import time
import warnings

import torch

from hpinn.models import HPINNConfig
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate.simulator import SimulationConfig, simulate
from hpinn.train import Progress, TrainConfig, fit, split_cycles


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=1, help="alternations LSTM, HPINN")
    parser.add_argument(
        "--motion-smoothing", type=float, default=2.0, help="HPINN window (s), as shipped"
    )
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        ds = simulate(
            SimulationConfig(shovel=load_shovel("wk55"), material=load_material("ore"),
                             n_cycles=args.cycles, noise=args.noise, seed=0)
        ).dataset  # fmt: skip
    print(f"{ds!r}, torch threads {torch.get_num_threads()}")
    rows: dict[str, tuple[float, float, float, int]] = {}
    epochs: dict[str, list[float]] = {"lstm": [], "hpinn": []}
    cpu: dict[str, list[float]] = {"lstm": [], "hpinn": []}
    for round_ in range(args.rounds):
        per_round = {}
        for kind in ("lstm", "hpinn"):
            seen: list[Progress] = []
            model = HPINNConfig(motion_smoothing=args.motion_smoothing) if kind == "hpinn" else None
            cfg = TrainConfig(model_kind=kind, model=model, epochs=args.epochs,
                              batch_size=args.batch_size, patience=args.epochs + 1,
                              seed=0)  # fmt: skip
            ends: list[float] = []

            def record(p: Progress, seen: list[Progress] = seen, ends: list[float] = ends) -> None:
                seen.append(p)
                ends.append(time.process_time())

            with tempfile.TemporaryDirectory() as tmp:
                result = fit(cfg, ds, tmp, progress=record)
            epochs[kind] += [p.epoch_s for p in seen]
            cpu[kind] += [b - a for a, b in itertools.pairwise(ends)]
            per_round[kind] = statistics.median(p.epoch_s for p in seen)
            last = seen[-1].validation
            train_ids, val_ids, _ = split_cycles(ds, cfg)
            rows[kind] = (statistics.median(epochs[kind]), last["hoist_r2"], last["crowd_r2"],
                          len(train_ids))  # fmt: skip
            if round_ == 0:
                print(f"{kind}: {result.epochs_run} epochs, {len(train_ids)} training + "
                      f"{len(val_ids)} validation cycles")  # fmt: skip
        ratio = per_round["hpinn"] / per_round["lstm"]
        print(f"round {round_ + 1}: LSTM {per_round['lstm']:.2f} s, HPINN "
              f"{per_round['hpinn']:.2f} s per epoch, {ratio:.2f}x")  # fmt: skip
    print(f"{'model':<6} {'epoch (s)':>10} {'val R² hoist':>13} {'val R² crowd':>13}")
    for kind, (epoch_s, h, c, _) in rows.items():
        print(f"{kind:<6} {epoch_s:>10.2f} {h:>13.4f} {c:>13.4f}")
    print(f"HPINN / LSTM epoch time: {rows['hpinn'][0] / rows['lstm'][0]:.2f}x "
          f"({rows['lstm'][3]} training cycles per epoch)")  # fmt: skip
    if cpu["lstm"] and cpu["hpinn"]:
        c_l, c_h = (statistics.median(cpu[k]) for k in ("lstm", "hpinn"))
        print(f"CPU time per epoch: LSTM {c_l:.2f} s, HPINN {c_h:.2f} s, HPINN / LSTM "
              f"{c_h / c_l:.2f}x (median of {len(cpu['lstm'])} epochs each)")  # fmt: skip


if __name__ == "__main__":
    main()
