"""Simulate a few dig cycles, fit the HPINN, load its checkpoint, predict a cycle, plot it.

    python examples/fit_and_predict.py --out runs/example            # about 2 minutes
    python examples/fit_and_predict.py --out /tmp/ex --cycles 12 --epochs 2

The same steps on the command line: ``hpinn simulate``, ``hpinn train``, ``hpinn evaluate``.
What each equation of the model is and where it lives: docs/model.md.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from hpinn.data import load_dataset, write_dataset
from hpinn.inference import Predictor, WindowInput
from hpinn.physics.config import load_material, load_shovel
from hpinn.simulate import SimulationConfig, simulate
from hpinn.train import TrainConfig, fit


def main(argv: Sequence[str] | None = None) -> Path:
    """Run the example; return the path of the figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--out", type=Path, default=Path("runs/example"), help="output folder")
    parser.add_argument("--cycles", type=int, default=60, help="simulated dig cycles (60)")
    parser.add_argument("--epochs", type=int, default=20, help="most training epochs (20)")
    parser.add_argument("--noise", type=float, default=0.05, help="noise fraction (0.05)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)

    # 1. simulate: WK-55 cycles at ±5 % noise, a 80/20 train/test split recorded in the file
    config = SimulationConfig(
        shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=args.cycles,
        noise=args.noise, seed=0, test_fraction=0.2,
    )  # fmt: skip
    data_file = write_dataset(simulate(config).dataset, args.out / "wk55.parquet")
    dataset = load_dataset(data_file)
    print(f"simulated {dataset!r}")

    # 2. fit the HPINN (J = α J_d + η J_e + λΩ); the best checkpoint goes to out/run/checkpoint
    train = TrainConfig(model_kind="hpinn", epochs=args.epochs, patience=5, batch_size=16)
    result = fit(train, dataset, args.out / "run")
    test = (result.metrics.get("test") or {}).get("metrics", {}).get("noisy", {})
    r2 = {ch: m["r2"] for ch, m in test.items()}
    print(f"trained {result.epochs_run} epochs in {result.elapsed_s:.0f} s; test R² {r2}")

    # 3. load the checkpoint (sha256 verified) and predict one test cycle from its motion
    predictor = Predictor.from_checkpoint(result.checkpoint_path)
    split = dataset.meta.split
    cycle = dataset.cycle(split.test[0] if split is not None else dataset.cycle_ids[0])
    # with noisy positions, send the measured derivatives too (differentiating noise amplifies it)
    motion = {name: cycle[name] for name in ("psi", "r", "psi_dot", "r_dot", "psi_ddot", "r_ddot")}
    window = WindowInput(**motion, depth=cycle["depth"], dt=cycle.dt)
    pred = predictor.predict([window])[0]

    # 4. plot the prediction against the recorded (noisy) and the clean forces
    t = np.arange(len(pred.hoist_force)) * cycle.dt
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, name, label in zip(
        axes, ("hoist_force", "crowd_force", "normal_resistance"),
        ("hoist force F_r (kN)", "crowd force F_h (kN)", "normal resistance F_n (kN)"),
        strict=True,
    ):  # fmt: skip
        if name != "normal_resistance":
            ax.plot(t, cycle[name] / 1e3, ".", ms=2, color="0.6", label="recorded")
            ax.plot(t, cycle[f"{name}_clean"] / 1e3, "k-", lw=1, label="clean truth")
        else:
            ax.plot(t, cycle[name] / 1e3, "k-", lw=1, label="truth (latent)")
        predicted = getattr(pred, name)
        if predicted is not None:
            ax.plot(t, predicted / 1e3, "--", color="C3", label="HPINN")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(label)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    figure = args.out / "prediction.png"
    fig.savefig(figure, dpi=100)
    plt.close(fig)
    print(f"wrote {figure}")
    return figure


if __name__ == "__main__":
    main()
