"""Where a field-scenario HPINN's latent F_n is wrong, and what it trades with (issue 10 §4).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/field_fn_diagnosis.py CHECKPOINT \
        [--seed S] [--cycles 300] [--noise 0.10]

Rebuilds the data of `benchmarks/field_comparison.py` (the same `field` simulation) and the
same data without noise (the same cycles: the noise has its own random stream), loads a
checkpoint trained on it, and decomposes the F_n error on the test cycles against the
simulator's truth. The diagnostic only; no training, nothing is selected on it.

**The budget.** The model's predicted motor forces hold its own equations exactly
(`hpinn.models._hpinn`): with G(q) the map [F_r, F_h] ↦ Q (Eq. 17), g_t, g_n the generalised
forces of a unit F_t and F_n (`MotionTerms.tangential_force`, `normal_force`),

    F̂_n g_n = Q_dyn(m̂_t, ṁ̂_t) − F̂_t g_t − G (F̂_motor − F̂_f)

and the simulator's truth holds the same with (m_t, F_t, F_f, F_motor) on the clean motion.
Projecting both on g_n (the metric 1/s_j² of J_d) makes F̂_n − F_n an exact sum of

* ``mass``: proj(Q_dyn(m̂) − Q_dyn(m)), the loaded-mass error (and its rate);
* ``tangential``: −(F̂_t − F_t) proj(g_t), the F_t error;
* ``friction``: proj(G (F̂_f − F_f)), the drive-friction error (true F_f from the clean motor
  forces: F_clean = F + tanh(v/v₀)(F₀ + μ|F|) solved for F, `hpinn.simulate.field`);
* ``motor``: −proj(G (F̂_motor − F_motor)), the model's motor-force error (what the fit to the
  noisy, lagged measurements leaves along F_n's direction);
* ``motion``: the truth's projected F_n on the fused (model's) motion minus on the clean one;

all on the model's motion terms, plus the truth's own closing error (the central-difference
ṁ_t; printed). Each row prints the RMS of the term (kN), its share of the error's variance
Cov(c, e)/Var(e) (the shares sum to 1), and the F_n R² (the metric of
`hpinn.evaluate`: mean per-cycle R²) the model would have with that term removed.

Also printed: per cycle the gain and offset of F̂_n on F_n (least squares over the samples
in the pile) and the best lag; the error by phase of the dig; the learned drive parameters.
"""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hpinn.checkpoint import load_checkpoint
from hpinn.models._features import masked_time_derivative
from hpinn.physics import dynamics
from hpinn.physics.config import load_material, load_shovel
from hpinn.physics.friction import drive_speeds
from hpinn.physics.loading import loaded_mass
from hpinn.simulate import SimulationConfig, simulate
from hpinn.simulate.field import FieldEffects
from hpinn.train import TrainConfig, split_cycles


def _data(cycles: int, noise: float) -> Any:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return simulate(SimulationConfig(
            shovel=load_shovel("wk55"), material=load_material("ore"), n_cycles=cycles,
            noise=noise, seed=0, field=FieldEffects(),
        )).dataset  # fmt: skip


def load_side(clean: Tensor, speed: Tensor, coulomb: float, fx: FieldEffects) -> Tensor:
    """F with F + tanh(v/v₀)(F₀ + μ|F|) = ``clean`` (N): the simulator's friction undone
    (monotone in F since μ < 1, so the branch F ≥ 0 or F < 0 is the one that fits)."""
    s = torch.tanh(speed / fx.friction_speed)
    base = clean - s * coulomb
    pos = base / (1 + s * fx.friction_load)
    neg = base / (1 - s * fx.friction_load)
    return torch.where(pos >= 0, pos, neg)


def per_cycle_r2(pred: Tensor, true: Tensor, mask: Tensor) -> float:
    """Mean per-cycle R² over the cycles with a varying truth (hpinn.evaluate.metrics)."""
    out = []
    for p, y, m in zip(pred, true, mask, strict=True):
        p, y = p[m], y[m]
        ss = float(((y - y.mean()) ** 2).sum())
        if ss > 0:
            out.append(1 - float(((p - y) ** 2).sum()) / ss)
    return float(np.mean(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--seed", type=int, default=0, help="the run's training seed (its split)")
    ap.add_argument("--cycles", type=int, default=300)
    ap.add_argument("--noise", type=float, default=0.10)
    args = ap.parse_args()
    fx = FieldEffects()
    data, clean_data = _data(args.cycles, args.noise), _data(args.cycles, 0.0)
    assert np.array_equal(data.column("depth"), clean_data.column("depth")), "not the same cycles"
    test = split_cycles(data, TrainConfig(model_kind="hpinn", seed=args.seed))[2]
    model = load_checkpoint(args.checkpoint).model.double().eval()
    batch = data.to_batch(test).to(torch.float64)
    clean = clean_data.to_batch(test).to(torch.float64)
    mask = batch.mask
    shovel = model.shovel
    sheave = (shovel.sheave_x, shovel.sheave_y)
    with torch.no_grad():
        held = model.prepared(batch)
        out = model._evaluate(held, None)
        terms_m = held.terms
        masses = dynamics.ShovelMasses.from_config(shovel)
        terms_c = dynamics.motion_terms(clean.q, clean.qd, clean.qdd, masses, sheave)
        scale = model.norm_generalized_scale.to(torch.float64)
        w = 1.0 / scale.square()

        def proj(x: Tensor, terms: dynamics.MotionTerms) -> Tensor:
            g = terms.normal_force
            return (x * g * w).sum(-1) / (g * g * w).sum(-1)

        # truth
        assert batch.normal_resistance is not None and batch.loaded_mass is not None
        assert batch.tangential_resistance is not None and clean.clean_motor_forces is not None
        f_n, f_t, m = batch.normal_resistance, batch.tangential_resistance, batch.loaded_mass
        m_rate = masked_time_derivative(m, batch.dt, mask)
        f_motor = clean.clean_motor_forces
        v = drive_speeds(clean.q, clean.qd, sheave)
        f0 = (fx.friction_coulomb * shovel.hoist_force_max,
              fx.friction_coulomb * shovel.crowd_force_max)  # fmt: skip
        f_load = torch.stack([load_side(f_motor[..., 0], v.hoist, f0[0], fx),
                              load_side(f_motor[..., 1], v.crowd, f0[1], fx)], -1)  # fmt: skip
        f_f = f_motor - f_load
        # model
        m_hat = out.loaded_mass
        m_hat_rate = masked_time_derivative(m_hat, batch.dt, mask)
        f_motor_hat = torch.stack([out.hoist_force, out.crowd_force], -1)
        f_f_hat = out.drive_friction if out.drive_friction is not None else torch.zeros_like(f_f)

        def implied(terms: dynamics.MotionTerms, mass: Tensor, rate: Tensor, ft: Tensor,
                    motor: Tensor, friction: Tensor) -> Tensor:  # fmt: skip
            load = motor - friction
            rhs = (terms.generalized_force(mass, rate) - ft[..., None] * terms.tangential_force
                   - terms.motor_generalized_force(load[..., 0], load[..., 1]))  # fmt: skip
            return proj(rhs, terms)

        truth_c = implied(terms_c, m, m_rate, f_t, f_motor, f_f)
        truth_m = implied(terms_m, m, m_rate, f_t, f_motor, f_f)
        model_m = implied(terms_m, m_hat, m_hat_rate, out.tangential_resistance, f_motor_hat,
                          f_f_hat)  # fmt: skip
        g_m = terms_m
        dq_mass = g_m.generalized_force(m_hat, m_hat_rate) - g_m.generalized_force(m, m_rate)
        df = f_f_hat - f_f
        dmot = f_motor_hat - f_motor
        parts = {
            "mass": proj(dq_mass, g_m),
            "tangential": -(out.tangential_resistance - f_t) * proj(g_m.tangential_force, g_m),
            "friction hoist": proj(g_m.motor_generalized_force(df[..., 0], 0 * df[..., 1]), g_m),
            "friction crowd": proj(g_m.motor_generalized_force(0 * df[..., 0], df[..., 1]), g_m),
            "motor hoist": -proj(g_m.motor_generalized_force(dmot[..., 0], 0 * dmot[..., 1]), g_m),
            "motor crowd": -proj(g_m.motor_generalized_force(0 * dmot[..., 0], dmot[..., 1]), g_m),
            "motion": truth_m - truth_c,
            "truth closing": truth_c - f_n,
            "model closing": out.normal_resistance - model_m,
        }
    err = out.normal_resistance - f_n
    sel = mask & (batch.depth > 0)  # the samples in the pile
    out_pile = mask & (batch.depth <= 0)
    e = err[sel]
    f_n_hat = out.normal_resistance

    def rms(x: Tensor, where: Tensor = sel) -> float:
        return float(x[where].square().mean().sqrt())

    def mean(x: Tensor, where: Tensor = sel) -> float:
        return float(x[where].mean())

    def r2_without(c: Tensor) -> float:
        return per_cycle_r2(f_n_hat - torch.where(mask, c, torch.zeros_like(c)), f_n, mask)

    print(f"test cycles {len(test)}, samples in the pile {int(sel.sum())}")
    print(f"F_n R² {per_cycle_r2(f_n_hat, f_n, mask):.4f}; F_n RMS (pile) {rms(f_n) / 1e3:.1f} "
          f"kN; error RMS {rms(err) / 1e3:.2f} kN, mean {mean(err) / 1e3:+.2f} kN")  # fmt: skip
    total = sum(parts.values())
    assert isinstance(total, Tensor)
    print(f"budget closes to {float((total - err)[sel].abs().max()) / 1e3:.3g} kN (max)")
    rows = {}
    var = float(((e - e.mean()) ** 2).mean())
    print("| term | RMS (kN) | mean (kN) | share of Var(e) | F_n R² without it |")
    print("|---|---|---|---|---|")
    for name, c in parts.items():
        cs = c[sel]
        share = float(((cs - cs.mean()) * (e - e.mean())).mean()) / var
        rows[name] = {"rms_kN": rms(c) / 1e3, "mean_kN": mean(c) / 1e3, "share": share,
                      "r2_without": r2_without(c)}  # fmt: skip
        print(f"| {name} | {rows[name]['rms_kN']:.2f} | {rows[name]['mean_kN']:+.2f} | "
              f"{share:+.3f} | {rows[name]['r2_without']:.4f} |")  # fmt: skip
    for combo in (("mass", "friction hoist", "friction crowd"), ("motor hoist", "motor crowd"),
                  ("friction hoist", "friction crowd"), ("mass", "tangential")):  # fmt: skip
        c = sum(parts[k] for k in combo)
        assert isinstance(c, Tensor)
        print(f"without {' + '.join(combo)}: F_n R² {r2_without(c):.4f}, RMS "
              f"{rms(c) / 1e3:.2f} kN")  # fmt: skip
    dm, dft = m_hat - m, out.tangential_resistance - f_t
    print(f"in the pile: m_t error RMS {rms(dm):.0f} kg, mean {mean(dm):+.0f} kg; F_t error RMS "
          f"{rms(dft) / 1e3:.1f} kN; friction error RMS hoist / crowd {rms(df[..., 0]) / 1e3:.1f}"
          f" / {rms(df[..., 1]) / 1e3:.1f} kN, mean {mean(df[..., 0]) / 1e3:+.1f} / "
          f"{mean(df[..., 1]) / 1e3:+.1f} kN; true friction RMS hoist / crowd "
          f"{rms(f_f[..., 0]) / 1e3:.1f} / {rms(f_f[..., 1]) / 1e3:.1f} kN")  # fmt: skip
    print(f"out of the pile: friction error RMS hoist / crowd "
          f"{rms(df[..., 0], out_pile) / 1e3:.1f} / {rms(df[..., 1], out_pile) / 1e3:.1f} kN; "
          f"m_t error RMS {rms(dm, out_pile):.0f} kg")  # fmt: skip
    for name, x in (("m_t error", dm), ("F_t error", dft), ("hoist friction error", df[..., 0]),
                    ("crowd friction error", df[..., 1]), ("hoist motor error", dmot[..., 0]),
                    ("crowd motor error", dmot[..., 1])):  # fmt: skip
        corr = float(np.corrcoef(x[sel].numpy(), e.numpy())[0, 1])
        print(f"corr(F_n error, {name}) = {corr:+.3f}")
    # per cycle: gain, offset, lag, the phase of the dig; and what the gain follows
    e_p = float(model.config.loaded_mass_prior_efficiency)  # the model's prior, as in training
    dens = float(model.material.density)
    swept = loaded_mass(torch.where(mask, held.depth, torch.zeros_like(held.depth)),
                        terms_m.speed, held.dt, width=shovel.dipper_width, density=e_p * dens,
                        capacity=shovel.dipper_capacity / e_p).mass  # fmt: skip
    gains, offsets, r2s, r2_aff, lags = [], [], [], [], []
    feats: dict[str, list[float]] = {"mass ratio m̂/m": [], "prior ratio swept/m": [],
                                     "F_t ratio F̂_t/F_t": [], "hoist friction error kN": [],
                                     "crowd friction error kN": []}  # fmt: skip
    phase_err = np.zeros((5, 3))
    for i in range(len(test)):
        s = sel[i]
        y, p = f_n[i][s].numpy(), f_n_hat[i][s].numpy()
        if len(y) < 5:
            continue
        a, b = np.polyfit(y, p, 1)
        gains.append(a)
        offsets.append(b / 1e3)
        full_y, full_p = f_n[i][mask[i]].numpy(), f_n_hat[i][mask[i]].numpy()
        ss = ((full_y - full_y.mean()) ** 2).sum()
        r2s.append(1 - ((full_p - full_y) ** 2).sum() / ss)
        fitted = np.where(s[mask[i]].numpy(), (full_p - b) / a, full_p)
        r2_aff.append(1 - ((fitted - full_y) ** 2).sum() / ss)
        lags.append(
            max(range(-5, 6), key=lambda k: -float(((np.roll(full_p, -k) - full_y) ** 2).sum()))
        )
        idx = np.nonzero(s.numpy())[0]
        frac = (idx - idx[0]) / max(1, idx[-1] - idx[0])
        for k in range(5):
            inb = (frac >= k / 5) & ((frac < (k + 1) / 5) if k < 4 else (frac <= 1))
            phase_err[k] += [np.square((p - y)[inb]).sum(), (p - y)[inb].sum(), inb.sum()]
        mm = float(m[i][s].mean())
        feats["mass ratio m̂/m"].append(float(m_hat[i][s].mean()) / mm)
        feats["prior ratio swept/m"].append(float(swept[i][s].mean()) / mm)
        feats["F_t ratio F̂_t/F_t"].append(float(out.tangential_resistance[i][s].sum()
                                               / f_t[i][s].sum()))  # fmt: skip
        feats["hoist friction error kN"].append(float(df[i, :, 0][s].mean()) / 1e3)
        feats["crowd friction error kN"].append(float(df[i, :, 1][s].mean()) / 1e3)

    def iqr(x: list[float]) -> str:
        return f"{np.percentile(x, 25):.3f}–{np.percentile(x, 75):.3f}"

    lag_counts = {int(k): int(n) for k, n in zip(*np.unique(lags, return_counts=True), strict=True)}
    print(f"per cycle: gain F̂_n/F_n median {np.median(gains):.3f} (IQR {iqr(gains)}), offset "
          f"median {np.median(offsets):+.1f} kN; R² mean {np.mean(r2s):.4f}, with each cycle's "
          f"gain and offset removed {np.mean(r2_aff):.4f}; best lag (samples, + = model late) "
          f"{lag_counts}")  # fmt: skip
    for name, vals in feats.items():
        c = float(np.corrcoef(vals, gains)[0, 1])
        print(f"per cycle: {name} median {np.median(vals):.3f} (IQR {iqr(vals)}); corr with the "
              f"F_n gain {c:+.3f}")  # fmt: skip
    print("phase of the dig (fifths of the time in the pile): RMS / mean error (kN)")
    for k in range(5):
        sq, sm, n = phase_err[k]
        print(f"  {k / 5:.1f}–{(k + 1) / 5:.1f}: {math.sqrt(sq / n) / 1e3:.1f} / "
              f"{sm / n / 1e3:+.1f}")  # fmt: skip
    sw = swept - m
    print(f"the loaded-mass prior's own error in the pile (swept-volume mass of the nominal "
          f"material at e_p = {e_p:g} − true m_t): RMS {rms(sw):.0f} kg, mean {mean(sw):+.0f} kg; "
          f"true m_t in the pile mean {mean(m):.0f} kg, max {float(m.max()):.0f} kg "
          f"(γV_cap {dens * shovel.dipper_capacity:.0f} kg)")  # fmt: skip
    print("worst cycles' R²:", [round(float(r2s[j]), 3) for j in np.argsort(r2s)[:8]])
    if model.drives is not None:
        with torch.no_grad():
            d = model.drives.parameters_si(model.norm_force_scale)
        learned = {k: [round(float(x), 4) for x in v] for k, v in d._asdict().items()
                   if v is not None}  # fmt: skip
        print("learned drives [hoist, crowd]:", learned)
    print(json.dumps({"parts": rows}))


if __name__ == "__main__":
    main()
