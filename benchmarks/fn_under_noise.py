"""Where the latent F_n error under heavy noise comes from, and HPINN variants against it.

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/fn_under_noise.py diagnose --noise 0.25
    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/fn_under_noise.py train \
        --data data/wk55-n25.parquet --variant default --variant cut --out /tmp/fn25

``diagnose`` simulates the paper's WK-55 cycles (seed 0, the first ``--cycles``) clean and at
``--noise``, applies the HPINN's motion fusion (`hpinn.models._features.smooth_motion`, window
``--window`` s) and asks how much F_n the *true* physics would infer from the motion it is
given: with the true masses, loaded mass, F_t and the clean motor forces, the F_n that the
equations of motion need (least squares over the two motor forces, sample by sample) is
compared with the true F_n; then each fused channel (q, q̇, q̈) alone replaces the clean one.
The rows say which channel's error reaches F_n and how much of it is a per-cycle offset.

``train`` trains the HPINN on a dataset file (made by ``hpinn simulate``) with each
``--variant``: ``default`` (the shipped settings) or a JSON object of `HPINNConfig` fields
(``cut`` is short for ``{"normal_inputs": "cut"}``), optionally ``@`` followed by a JSON object
of `TrainConfig` fields; it prints the test split's F_n, m_t, hoist and crowd figures against
the clean truth, one line per variant (one torch thread each, run one after the other).

``ensemble`` predicts the data's test split with each ``--checkpoint`` and with the mean of
their predictions (a seed ensemble; ``--subsets K``: also every ensemble of K members), and
prints the same figures for each, with the per-cycle F_n R² behind the mean (the median
cycle, the cycles below 0.5, the mean without the five worst, and those five with the rank of
their F_n variance among the test cycles, 0 the smallest).

``offset`` asks whether the per-cycle position offset can be estimated from the cycle's own
samples out of the pile (F_t = F_n = 0 there): with the file's rigid body and the measured
motor forces, one Gauss–Newton step for a constant δψ, δr per cycle (maximum a posteriori
with the offset's known prior σ/√N), compared with the true offset of the fused positions.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from hpinn.physics import kinematics, loading
from hpinn.physics.config import MaterialConfig, ShovelConfig, load_material, load_shovel
from hpinn.physics.dynamics import ShovelMasses, motor_forces_from_motion
from hpinn.types import SequenceBatch

SHORT = {"default": "{}", "cut": '{"normal_inputs": "cut"}'}


def _implied_normal(
    batch: SequenceBatch, motor: torch.Tensor, sh: ShovelConfig, material: MaterialConfig
) -> torch.Tensor:
    """F_n (N) that the equations of motion need, given the batch's motion and true latents."""
    q, qd, qdd = batch.q, batch.qd, batch.qdd
    assert batch.loaded_mass is not None and batch.tangential_resistance is not None
    speed = kinematics.tip_velocity(q[..., 0], q[..., 1], qd[..., 0], qd[..., 1],
                                    sh.dipper_length).norm(dim=-1)  # fmt: skip
    load = loading.loaded_mass(batch.depth, speed, batch.dt, width=sh.dipper_width,
                               density=material.density, capacity=sh.dipper_capacity)  # fmt: skip
    masses = ShovelMasses.from_config(sh, loaded_mass=batch.loaded_mass)
    sheave = (sh.sheave_x, sh.sheave_y)
    f_t = batch.tangential_resistance
    zero = motor_forces_from_motion(q, qd, qdd, masses, sheave, f_t, torch.zeros_like(f_t),
                                    load.rate)  # fmt: skip
    unit = motor_forces_from_motion(q, qd, qdd, masses, sheave, f_t, torch.full_like(f_t, 1e5),
                                    load.rate)  # fmt: skip
    s = torch.stack([unit.hoist - zero.hoist, unit.crowd - zero.crowd], -1) / 1e5
    r = motor - torch.stack([zero.hoist, zero.crowd], -1)
    return (s * r).sum(-1) / (s * s).sum(-1)


def diagnose(args: argparse.Namespace) -> None:
    from hpinn.models._features import hold_padding, smooth_motion
    from hpinn.simulate import SimulationConfig, simulate

    shovel, ore = load_shovel("wk55"), load_material("ore")
    sets = {}
    for a in (0.0, args.noise):
        cfg = SimulationConfig(shovel=shovel, material=ore, n_cycles=args.cycles, noise=a, seed=0)
        sets[a] = simulate(cfg).dataset.to_batch(dtype=torch.float64)
    clean, noisy = sets[0.0], sets[args.noise]
    fused = smooth_motion(hold_padding(noisy), args.window)
    assert clean.normal_resistance is not None and clean.clean_motor_forces is not None
    truth, inside = clean.normal_resistance, clean.depth > 0.05
    print(f"noise ±{100 * args.noise:g} %, {args.cycles} cycles, fusion window {args.window} s; "
          f"true F_n in the pile: mean {truth[inside].mean() / 1e3:.1f} kN, "
          f"RMS {truth[inside].pow(2).mean().sqrt() / 1e3:.1f} kN")  # fmt: skip
    print("| motion given to the true physics | implied F_n mean − truth (kN) | RMS error (kN) "
          "| of which per-cycle mean (kN) |")  # fmt: skip
    print("|---|---|---|---|")
    rows = (("clean", ()), ("fused q̈ only", ("qdd",)), ("fused q̇ only", ("qd",)),
            ("fused q only", ("q",)), ("fused q, q̇, q̈", ("q", "qd", "qdd")))  # fmt: skip
    for label, names in rows:
        b = replace(clean, **{n: getattr(fused, n) for n in names})
        err = (_implied_normal(b, clean.clean_motor_forces, shovel, ore) - truth).where(inside, 0.0)
        count = inside.sum(1).clamp(min=1)
        per_cycle = err.sum(1) / count
        rms = err[inside].pow(2).mean().sqrt()
        offset = (per_cycle.pow(2) * count).sum().div(count.sum()).sqrt()
        print(f"| {label} | {err[inside].mean() / 1e3:+.2f} | {rms / 1e3:.2f} | "
              f"{offset / 1e3:.2f} |")  # fmt: skip
    for n, unit in (("q", "rad, m"), ("qd", "rad/s, m/s"), ("qdd", "rad/s², m/s²")):
        e = (getattr(fused, n) - getattr(clean, n))[clean.mask]
        print(f"fused {n} error ({unit}): mean {e.mean(0).numpy().round(5).tolist()}, "
              f"RMS {e.pow(2).mean(0).sqrt().numpy().round(5).tolist()}")  # fmt: skip
    err_q = fused.q - clean.q
    mean_q = (err_q * clean.mask.unsqueeze(-1)).sum(1) / clean.mask.sum(1, keepdim=True)
    print(
        f"per-cycle mean of the fused q error, RMS over cycles: "
        f"{mean_q.pow(2).mean(0).sqrt().numpy().round(5).tolist()} (rad, m)"
    )


def train(args: argparse.Namespace) -> None:
    from hpinn.data import load_dataset
    from hpinn.models import HPINNConfig
    from hpinn.train import TrainConfig, fit

    data = load_dataset(args.data)
    for variant in args.variant:
        model_text, _, train_text = variant.partition("@")
        model_kwargs = json.loads(SHORT.get(model_text, model_text) or "{}")
        train_kwargs = json.loads(train_text or "{}")
        t0 = time.perf_counter()
        cfg = TrainConfig(model_kind="hpinn", model=HPINNConfig(**model_kwargs), seed=args.seed,
                          threads=1, **train_kwargs)  # fmt: skip
        name = variant.replace("/", "_").replace(" ", "")
        result = fit(cfg, data, args.out / name)
        c = result.metrics["test"]["metrics"]["clean"]
        print(json.dumps({
            "variant": variant, "F_n_r2": c["normal_resistance"]["r2"],
            "F_n_rmse_kN": c["normal_resistance"]["rmse"] / 1e3,
            "m_t_r2": c["loaded_mass"]["r2"], "hoist_r2": c["hoist_force"]["r2"],
            "hoist_rmse_kN": c["hoist_force"]["rmse"] / 1e3,
            "crowd_r2": c["crowd_force"]["r2"], "crowd_rmse_kN": c["crowd_force"]["rmse"] / 1e3,
            "epochs": result.epochs_run, "still_improving": result.still_improving,
            "train_s": round(time.perf_counter() - t0, 1),
        }), flush=True)  # fmt: skip


def offset(args: argparse.Namespace) -> None:
    """Can a cycle's own out-of-pile samples identify its position offset? (module doc)"""
    from hpinn.models._features import hold_padding, smooth_motion
    from hpinn.simulate import SimulationConfig, simulate

    torch.set_num_threads(1)
    shovel, ore = load_shovel("wk55"), load_material("ore")
    sets = {}
    for a in (0.0, args.noise):
        cfg = SimulationConfig(shovel=shovel, material=ore, n_cycles=args.cycles, noise=a, seed=0)
        sets[a] = simulate(cfg).dataset.to_batch(dtype=torch.float64)
    clean, noisy = sets[0.0], sets[args.noise]
    assert noisy.motor_forces is not None
    fused = smooth_motion(hold_padding(noisy), args.window)
    mask, depth = clean.mask, clean.depth
    steps = torch.arange(depth.shape[1])
    inside = (depth > 0) & mask
    first = torch.where(inside, steps, depth.shape[1]).min(1).values
    empty = (steps < first[:, None]) & mask  # before the first contact: F = 0, no load
    masses = ShovelMasses.from_config(shovel)
    zero = torch.zeros_like(depth)

    def motors(q: torch.Tensor) -> torch.Tensor:
        f = motor_forces_from_motion(q, fused.qd, fused.qdd, masses,
                                     (shovel.sheave_x, shovel.sheave_y), zero, zero)  # fmt: skip
        return torch.stack([f.hoist, f.crowd], -1)

    f0 = motors(fused.q)
    sigma = args.noise / 3**0.5 * f0.abs().clamp(min=1e3)  # U(−a, a) noise: σ = a|F|/√3
    res = (noisy.motor_forces - f0) / sigma
    jac = []
    for k, h in ((0, 1e-4), (1, 1e-3)):
        dq = torch.zeros(2, dtype=torch.float64)
        dq[k] = h
        jac.append((motors(fused.q + dq) - f0) / sigma / h)
    j = torch.stack(jac, -1) * empty[..., None, None]
    info = torch.einsum("btck,btcl->bkl", j, j)
    true = ((fused.q - clean.q) * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
    prior_sd = true.pow(2).mean(0).sqrt()
    est = -torch.linalg.solve(info + torch.diag(prior_sd.pow(-2)),
                              torch.einsum("btck,btc->bk", j, res))  # fmt: skip
    print(f"noise ±{100 * args.noise:g} %, {args.cycles} cycles, window {args.window} s; "
          f"samples out of the pile before contact per cycle: "
          f"{empty.sum(1).double().mean():.1f}")  # fmt: skip
    print("| joint | true offset RMS | information / prior precision (median) | estimate RMS "
          "| corr(estimate, truth) | offset RMS after correction |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for k, name in enumerate(("ψ (rad)", "r (m)")):
        ratio = info[:, k, k].median() * prior_sd[k] ** 2
        corr = torch.corrcoef(torch.stack([est[:, k], true[:, k]]))[0, 1]
        after = (true[:, k] - est[:, k]).pow(2).mean().sqrt()
        print(f"| {name} | {prior_sd[k]:.4f} | {ratio:.3f} | {est[:, k].pow(2).mean().sqrt():.4f} "
              f"| {corr:.2f} | {after:.4f} |")  # fmt: skip


def ensemble(args: argparse.Namespace) -> None:
    """Each checkpoint alone, then the mean of their predictions, on the data's test split."""
    from hpinn.checkpoint import load_checkpoint
    from hpinn.data import load_dataset
    from hpinn.evaluate.report import evaluate_prediction, predict_batch
    from hpinn.types import LoadPrediction

    torch.set_num_threads(1)
    data = load_dataset(args.data)
    assert data.meta.split is not None
    batch = data.to_batch(data.meta.split.test)
    preds = []

    assert batch.normal_resistance is not None
    truth, w = batch.normal_resistance.double(), batch.mask.double()
    mean_t = (truth * w).sum(1) / w.sum(1)
    sst = (((truth - mean_t[:, None]) * w) ** 2).sum(1)  # per cycle, as channel_metrics
    rank = sst.argsort().argsort()  # 0: the cycle with the smallest F_n variance

    def line(label: str, pred: LoadPrediction) -> None:
        c = evaluate_prediction(pred, batch).to_dict()["metrics"]["clean"]
        assert pred.normal_resistance is not None
        r2 = 1 - (((pred.normal_resistance.double() - truth) * w) ** 2).sum(1) / sst
        worst = r2.argsort()[:5]
        print(json.dumps({"model": label, "F_n_r2": round(c["normal_resistance"]["r2"], 4),
                          "F_n_rmse_kN": round(c["normal_resistance"]["rmse"] / 1e3, 2),
                          "m_t_r2": round(c["loaded_mass"]["r2"], 4),
                          "hoist_rmse_kN": round(c["hoist_force"]["rmse"] / 1e3, 2),
                          "crowd_rmse_kN": round(c["crowd_force"]["rmse"] / 1e3, 2),
                          "F_n_r2_median_cycle": round(float(r2.median()), 3),
                          "cycles_below_0.5": int((r2 < 0.5).sum()),
                          "F_n_r2_without_worst_5": round(float(r2.sort().values[5:].mean()), 4),
                          "worst_5": {"cycle_index": worst.tolist(),
                                      "r2": [round(float(x), 2) for x in r2[worst]],
                                      "variance_rank": rank[worst].tolist()}}),
              flush=True)  # fmt: skip

    def average(members: list[LoadPrediction]) -> LoadPrediction:
        out = {}
        for name in ("hoist_force", "crowd_force", "tangential_resistance",
                     "normal_resistance", "loaded_mass"):  # fmt: skip
            values = [getattr(p, name) for p in members]
            out[name] = torch.stack(values).mean(0)
        return LoadPrediction(**out)

    for path in args.checkpoint:
        pred = predict_batch(load_checkpoint(path).model, batch)
        preds.append(pred)
        line(str(path), pred)
    if args.subsets:
        import itertools

        for combo in itertools.combinations(range(len(preds)), args.subsets):
            line(f"mean of members {list(combo)}", average([preds[i] for i in combo]))
    line(f"mean of {len(preds)}", average(preds))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("diagnose")
    d.add_argument("--noise", type=float, default=0.25)
    d.add_argument("--cycles", type=int, default=200)
    d.add_argument("--window", type=float, default=2.0)
    t = sub.add_parser("train")
    t.add_argument("--data", type=Path, required=True)
    t.add_argument("--variant", action="append", default=None)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", type=Path, default=Path("/tmp/fn-under-noise"))
    o = sub.add_parser("offset")
    o.add_argument("--noise", type=float, default=0.25)
    o.add_argument("--cycles", type=int, default=200)
    o.add_argument("--window", type=float, default=2.0)
    e = sub.add_parser("ensemble")
    e.add_argument("--data", type=Path, required=True)
    e.add_argument("--checkpoint", type=Path, action="append", required=True)
    e.add_argument("--subsets", type=int, default=0, help="also every ensemble of this size")
    args = ap.parse_args()
    if args.command == "diagnose":
        diagnose(args)
    elif args.command == "offset":
        offset(args)
    elif args.command == "ensemble":
        ensemble(args)
    else:
        args.variant = args.variant or ["default"]
        train(args)


if __name__ == "__main__":
    main()
