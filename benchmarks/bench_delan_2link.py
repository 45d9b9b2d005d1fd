"""How low the generic DeLaN's tau_mse gets within a time budget on a simulated 2-link arm.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/bench_delan_2link.py --time-limit 600

The data: `hpinn.robot.two_link_dataset` (closed-form 2-link planar arm in a vertical plane,
links 1.0 kg/0.35 m and 0.6 kg/0.30 m, smooth random trajectories, 100 Hz), 100 trajectories
of 4 s; 20 % of the trajectories are the test set. Prints the test tau_mse (Σ joints, mean over
samples, as the DeLaN reference), the relative figure and the training time.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from hpinn.robot import RobotTrainConfig, fit_robot, two_link_dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--time-limit", type=float, default=600.0)
    ap.add_argument("--trajectories", type=int, default=100)
    ap.add_argument("--torque-noise", type=float, default=0.0)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    data = two_link_dataset(args.trajectories, duration=4.0, dt=0.01,
                            torque_noise=args.torque_noise, seed=0)  # fmt: skip
    cfg = RobotTrainConfig(epochs=100_000, patience=10_000, time_limit_s=args.time_limit,
                           hidden=args.hidden, batch_size=args.batch_size,
                           learning_rate=args.lr, threads=args.threads)  # fmt: skip
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        result = fit_robot(cfg, data, tmp)
    print(json.dumps({
        "samples": data.n_samples, "mean_sum_tau2": float((data.tau**2).sum(1).mean()),
        "epochs": result.epochs_run, "best_epoch": result.best_epoch,
        "wall_s": time.perf_counter() - t0, "still_improving": result.still_improving,
        "test": result.metrics["test"], "validation": result.metrics["validation"],
        "torque_noise": args.torque_noise,
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
