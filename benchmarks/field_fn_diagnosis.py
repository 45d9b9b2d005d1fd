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
    in_pile = mask & (batch.depth > 0)
    sel = in_pile
    e = err[sel]
    print(f"test cycles {len(test)}, samples in the pile {int(sel.sum())}")
    print(f"F_n R² {per_cycle_r2(out.normal_resistance, f_n, mask):.4f}; F_n RMS (pile) "
          f"{float(f_n[sel].square().mean().sqrt()) / 1e3:.1f} kN; error RMS "
          f"{float(e.square().mean().sqrt()) / 1e3:.2f} kN, mean {float(e.mean()) / 1e3:+.2f} kN")  # fmt: skip
    total = sum(parts.values())
    print(f"budget closes to {float((total - err)[sel].abs().max()) / 1e3:.3g} kN (max)")
    rows = {}
    var = float(((e - e.mean()) ** 2).mean())
    print("| term | RMS (kN) | mean (kN) | share of Var(e) | F_n R² without it |")
    print("|---|---|---|---|---|")
    for name, c in parts.items():
        cs = c[sel]
        share = float(((cs - cs.mean()) * (e - e.mean())).mean()) / var
        r2 = per_cycle_r2(out.normal_resistance - torch.where(mask, c, torch.zeros_like(c)), f_n, mask)
        rows[name] = {"rms_kN": float(cs.square().mean().sqrt()) / 1e3,
                      "mean_kN": float(cs.mean()) / 1e3, "share": share, "r2_without": r2}  # fmt: skip
        print(f"| {name} | {rows[name]['rms_kN']:.2f} | {rows[name]['mean_kN']:+.2f} | "
              f"{share:+.3f} | {r2:.4f} |")  # fmt: skip
    # pairs: friction + mass (the trade), motor total
    for combo in (("mass", "friction hoist", "friction crowd"), ("motor hoist", "motor crowd"),
                  ("friction hoist", "friction crowd"), ("mass", "tangential")):  # fmt: skip
        c = sum(parts[k] for k in combo)
        r2 = per_cycle_r2(out.normal_resistance - torch.where(mask, c, torch.zeros_like(c)), f_n, mask)
        print(f"without {' + '.join(combo)}: F_n R² {r2:.4f}, RMS {float(c[sel].square().mean().sqrt()) / 1e3:.2f} kN")
    # errors themselves
    dm = (m_hat - m)[sel]
    print(f"m_t error RMS {float(dm.square().mean().sqrt()):.0f} kg, mean {float(dm.mean()):+.0f} kg; "
          f"F_t error RMS {float((out.tangential_resistance - f_t)[sel].square().mean().sqrt()) / 1e3:.1f} kN; "
          f"friction error RMS hoist / crowd {float(df[..., 0][sel].square().mean().sqrt()) / 1e3:.1f} / "
          f"{float(df[..., 1][sel].square().mean().sqrt()) / 1e3:.1f} kN, mean "
          f"{float(df[..., 0][sel].mean()) / 1e3:+.1f} / {float(df[..., 1][sel].mean()) / 1e3:+.1f} kN; "
          f"true friction in the pile RMS hoist / crowd {float(f_f[..., 0][sel].square().mean().sqrt()) / 1e3:.1f} / "
          f"{float(f_f[..., 1][sel].square().mean().sqrt()) / 1e3:.1f} kN")  # fmt: skip
    out_pile = mask & (batch.depth <= 0)
    print(f"out of the pile: friction error RMS hoist / crowd "
          f"{float(df[..., 0][out_pile].square().mean().sqrt()) / 1e3:.1f} / "
          f"{float(df[..., 1][out_pile].square().mean().sqrt()) / 1e3:.1f} kN; m_t error RMS "
          f"{float((m_hat - m)[out_pile].square().mean().sqrt()):.0f} kg")  # fmt: skip
    for name, x in (("m_t error", m_hat - m), ("F_t error", out.tangential_resistance - f_t),
                    ("hoist friction error", df[..., 0]), ("crowd friction error", df[..., 1]),
                    ("hoist motor error", dmot[..., 0]), ("crowd motor error", dmot[..., 1])):  # fmt: skip
        xs = x[sel]
        corr = float(np.corrcoef(xs.numpy(), e.numpy())[0, 1])
        print(f"corr(F_n error, {name}) = {corr:+.3f}")
    # per cycle: gain, offset, lag; phase
    gains, offsets, r2s, r2_aff, lags = [], [], [], [], []
    phase_err = np.zeros((5, 3))
    for i in range(len(test)):
        s = sel[i]
        y, p = f_n[i][s].numpy(), out.normal_resistance[i][s].numpy()
        if len(y) < 5:
            continue
        a, b = np.polyfit(y, p, 1)
        gains.append(a)
        offsets.append(b / 1e3)
        full_y, full_p = f_n[i][mask[i]].numpy(), out.normal_resistance[i][mask[i]].numpy()
        ss = ((full_y - full_y.mean()) ** 2).sum()
        r2s.append(1 - ((full_p - full_y) ** 2).sum() / ss)
        fitted = np.where(s[mask[i]].numpy(), (full_p - b) / a, full_p)
        r2_aff.append(1 - ((fitted - full_y) ** 2).sum() / ss)
        best = max(range(-5, 6), key=lambda k: -(((np.roll(full_p, -k) - full_y) ** 2).sum()))
        lags.append(best)
        idx = np.nonzero(s.numpy())[0]
        frac = (idx - idx[0]) / max(1, idx[-1] - idx[0])
        ei = (p - y)
        for k in range(5):
            inb = (frac >= k / 5) & (frac < (k + 1) / 5 if k < 4 else frac <= 1)
            phase_err[k] += [np.square(ei[inb]).sum(), ei[inb].sum(), inb.sum()]
    print(f"per cycle: gain F̂_n/F_n median {np.median(gains):.3f} (IQR {np.percentile(gains, 25):.3f}–"
          f"{np.percentile(gains, 75):.3f}), offset median {np.median(offsets):+.1f} kN; "
          f"R² mean {np.mean(r2s):.4f}, with each cycle's gain and offset removed {np.mean(r2_aff):.4f}; "
          f"best lag (samples, + = model late) {dict(zip(*np.unique(lags, return_counts=True)))}")  # fmt: skip
    print("phase of the dig (fifths of the time in the pile): RMS / mean error (kN)")
    for k in range(5):
        sq, sm, n = phase_err[k]
        print(f"  {k / 5:.1f}–{(k + 1) / 5:.1f}: {math.sqrt(sq / n) / 1e3:.1f} / {sm / n / 1e3:+.1f}")
    # per cycle: what the gain follows
    from hpinn.physics.loading import loaded_mass

    e_p = float(model.config.loaded_mass_prior_efficiency)  # the model's prior, as in training
    dens = float(model.material.density)
    swept = loaded_mass(torch.where(mask, held.depth, torch.zeros_like(held.depth)),
                        terms_m.speed, held.dt, width=shovel.dipper_width, density=e_p * dens,
                        capacity=shovel.dipper_capacity / e_p).mass  # fmt: skip
    feats: dict[str, list[float]] = {"mass ratio m̂/m": [], "prior ratio swept/m": [],
                                     "F_t ratio F̂_t/F_t": [], "hoist friction error kN": []}  # fmt: skip
    kept = []
    for i in range(len(test)):
        s = sel[i]
        if int(s.sum()) < 5:
            continue
        kept.append(i)
        mm = float(m[i][s].mean())
        feats["mass ratio m̂/m"].append(float(m_hat[i][s].mean()) / mm)
        feats["prior ratio swept/m"].append(float(swept[i][s].mean()) / mm)
        feats["F_t ratio F̂_t/F_t"].append(float(out.tangential_resistance[i][s].sum() / f_t[i][s].sum()))
        feats["hoist friction error kN"].append(float(df[i, :, 0][s].mean()) / 1e3)
    for name, vals in feats.items():
        c = float(np.corrcoef(vals, gains)[0, 1])
        print(f"per cycle: {name} median {np.median(vals):.3f} (IQR {np.percentile(vals, 25):.3f}–"
              f"{np.percentile(vals, 75):.3f}); corr with the F_n gain {c:+.3f}")  # fmt: skip
    sw = (swept - m)[sel]
    print(f"the loaded-mass prior's own error in the pile (swept-volume mass of the nominal "
          f"material at e_p = {e_p:g} − true m_t): RMS {float(sw.square().mean().sqrt()):.0f} kg, mean "
          f"{float(sw.mean()):+.0f} kg; true m_t in the pile mean {float(m[sel].mean()):.0f} kg, "
          f"max {float(m.max()):.0f} kg (γV_cap {dens * shovel.dipper_capacity:.0f} kg)")  # fmt: skip
    # the worst cycles' R²
    order = np.argsort(r2s)
    print("worst cycles' R²:", [round(float(r2s[j]), 3) for j in order[:8]])
    with torch.no_grad():
        p = model.drives.parameters_si(model.norm_force_scale)
    print("learned drives:", {k: [round(float(x), 4) for x in v] for k, v in p._asdict().items()
                              if v is not None})  # fmt: skip
    print(json.dumps({"parts": rows}))


if __name__ == "__main__":
    main()
