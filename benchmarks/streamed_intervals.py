"""Coverage of single windows streamed with their shovel's history (issue 10 §2).

    PYTHONPATH=. OMP_NUM_THREADS=1 python benchmarks/streamed_intervals.py \
        --cycles 160 --test-seed 200,300 --out /tmp/streamed [--noise 0.1] [--max-blocks 4]

The calibration study of `benchmarks/latent_intervals.py` (the shipped checkpoint, seven
cases at ``--noise``: exact, masses ×0.9 / ×1.1, sheave ±0.3 m, material ``face-true``,
combined; ``--cycles`` calibration cycles per case, seeds 100+, calibrated per case with
case types, blocks of 40) is written into a copy of the checkpoint. Each held-out case
(seeds ``--test-seed``+) is then streamed **one window (cycle) per call** through
`hpinn.inference.Predictor.predict(..., intervals=True, measured=..., histories=[h])` with
one `hpinn.case_history.CaseHistory` per case (a shovel), in cycle order, as a mine sends
them. Printed per case: the coverage / mean width at 90 % of F_t, F_n (samples in the pile)
and m_t (all samples), counting every window (the first block's too, which get the
per-window intervals): the figure of record; the same over the windows from the first
block on, and over the first block's windows alone; and side by side, computed in the same
run on the same cycles, the per-window intervals without a history (the library's and the
API's before) and the per-file ones (`dataset_intervals`: ``hpinn predict``). Also each
case's type and Z at the end of its stream against the per-file type and Z.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from hpinn.case_history import DEFAULT_HISTORY_BLOCKS, CaseHistory
from hpinn.checkpoint import default_checkpoint_path, load_checkpoint, set_uncertainty
from hpinn.inference import Predictor, WindowInput
from hpinn.types import SequenceBatch
from hpinn.uncertainty import (
    DEFAULT_BLOCK_WINDOWS,
    LATENTS,
    PERTURBATION_SETS,
    Calibration,
    batch_intervals,
    calibrate,
    concatenate_batches,
    dataset_report,
    dataset_sensitivities,
)

SHORT = {"tangential_resistance": "F_t", "normal_resistance": "F_n", "loaded_mass": "m_t"}


def windows_of(batch: SequenceBatch) -> tuple[list[WindowInput], list[tuple[Any, Any]]]:
    """Each cycle of ``batch`` as a window (its samples and derivatives) and its measured
    (hoist, crowd) forces."""
    assert batch.motor_forces is not None
    q, qd, qdd = (x.double().numpy() for x in (batch.q, batch.qd, batch.qdd))
    depth, dt = batch.depth.double().numpy(), batch.dt.double().numpy()
    forces = batch.motor_forces.double().numpy()
    lengths = batch.mask.numpy().sum(axis=1)
    out, measured = [], []
    for i, n in enumerate(lengths):
        out.append(WindowInput(psi=q[i, :n, 0], r=q[i, :n, 1], depth=depth[i, :n],
                               dt=float(dt[i]), psi_dot=qd[i, :n, 0], r_dot=qd[i, :n, 1],
                               psi_ddot=qdd[i, :n, 0], r_ddot=qdd[i, :n, 1]))  # fmt: skip
        measured.append((forces[i, :n, 0], forces[i, :n, 1]))
    return out, measured


class Tally:
    """Inside / scored sample counts and the summed width per latent."""

    def __init__(self) -> None:
        self.inside = dict.fromkeys(LATENTS, 0)
        self.count = dict.fromkeys(LATENTS, 0)
        self.width = dict.fromkeys(LATENTS, 0.0)

    def add(self, name: str, y: np.ndarray, lo: np.ndarray, hi: np.ndarray, m: np.ndarray) -> None:
        self.inside[name] += int(np.sum((y[m] >= lo[m]) & (y[m] <= hi[m])))
        self.count[name] += int(m.sum())
        self.width[name] += float(np.sum(hi[m] - lo[m]))

    def merge(self, other: Tally) -> None:
        for n in LATENTS:
            self.inside[n] += other.inside[n]
            self.count[n] += other.count[n]
            self.width[n] += other.width[n]

    def report(self) -> dict[str, dict[str, float]]:
        return {
            n: {
                "coverage": self.inside[n] / self.count[n] if self.count[n] else float("nan"),
                "mean_width": self.width[n] / self.count[n] if self.count[n] else float("nan"),
                "samples": self.count[n],
            }
            for n in LATENTS
        }


def _scored(name: str, depth: np.ndarray) -> np.ndarray:
    return depth > 0 if name != "loaded_mass" else np.ones(depth.shape, dtype=bool)


def stream_case(
    pred: Predictor, batch: SequenceBatch, block: int, max_blocks: int
) -> dict[str, Any]:
    """One case streamed window by window with one history (module docstring)."""
    cal = pred.calibration
    assert cal is not None
    windows, measured = windows_of(batch)
    history = CaseHistory.for_calibration(cal, max_blocks=max_blocks)
    tallies = {"all": Tally(), "first_block": Tally(), "after": Tally()}
    typed_windows = 0
    biased = dict.fromkeys(LATENTS, 0)
    t0 = time.perf_counter()
    for i, (w, m) in enumerate(zip(windows, measured, strict=True)):
        [p] = pred.predict([w], intervals=True, measured=[m], histories=[history])
        assert p.intervals is not None
        typed_windows += bool(p.case_types)
        for name, kind in (p.case_types or {}).items():
            biased[name] += kind.kind == "biased"
        depth = np.asarray(w.depth)
        part = "first_block" if i < block - 1 else "after"
        for name in LATENTS:
            truth = getattr(batch, name)[i, : p.steps].double().numpy()
            iv = p.intervals[name]
            for key in ("all", part):
                tallies[key].add(name, truth, iv.lower, iv.upper, _scored(name, depth))
    seconds = time.perf_counter() - t0
    return {
        "tallies": tallies,
        "final": {SHORT[n]: history.z(n) for n in LATENTS},
        "final_kind": {
            SHORT[n]: (k.kind if (k := history.case(n, cal)) else None) for n in LATENTS
        },
        "typed_windows": typed_windows,
        "biased_windows": {SHORT[n]: v for n, v in biased.items()},
        "ms_per_window": seconds / len(windows) * 1e3,
    }


def cost(pred: Predictor, batch: SequenceBatch, block: int, repeats: int) -> dict[str, float]:
    """Median ms of one single-window call over ``repeats`` windows after the first block:
    plain (no intervals), per-window intervals with forces (no history), and with the
    shovel's history (typed); same process, same windows, interleaved."""
    cal = pred.calibration
    assert cal is not None
    windows, measured = windows_of(batch)
    history = CaseHistory.for_calibration(cal)
    for w, m in zip(windows[:block], measured[:block], strict=True):
        pred.predict([w], intervals=True, measured=[m], histories=[history])
    runs: dict[str, list[float]] = {"plain": [], "per_window": [], "history": []}
    for w, m in zip(windows[block : block + repeats], measured[block : block + repeats],
                    strict=True):  # fmt: skip
        for label, kw in (("plain", {}), ("per_window", {"intervals": True, "measured": [m]}),
                          ("history", {"intervals": True, "measured": [m],
                                       "histories": [history]})):  # fmt: skip
            t = time.perf_counter()
            pred.predict([w], **kw)  # type: ignore[arg-type]
            runs[label].append((time.perf_counter() - t) * 1e3)
    out = {f"{k}_ms": float(np.median(v)) for k, v in runs.items()}
    out["ratio_per_window"] = out["per_window_ms"] / out["plain_ms"]
    out["ratio_history"] = out["history_ms"] / out["plain_ms"]
    return out


def batch_tally(intervals: dict[str, Any], batch: SequenceBatch) -> Tally:
    """The intervals ``(B, T)`` of a whole case scored as `stream_case` scores them."""
    out = Tally()
    mask, depth = batch.mask.numpy(), batch.depth.double().numpy()
    for name in LATENTS:
        y = getattr(batch, name).double().numpy()
        iv = intervals[name]
        out.add(name, y, iv.lower, iv.upper, mask & _scored(name, depth))
    return out


def _cell(rep: dict[str, dict[str, float]], n: str) -> str:
    unit, scale = ("t", 1e3) if n == "loaded_mass" else ("kN", 1e3)
    return f"{rep[n]['coverage']:.3f} / {rep[n]['mean_width'] / scale:.1f} {unit}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--cycles", type=int, default=160, help="cycles per case and split")
    ap.add_argument("--noise", type=float, default=0.10)
    ap.add_argument("--test-seed", default="200", help="first seed(s) of the held-out cycles")
    ap.add_argument("--block-windows", type=int, default=DEFAULT_BLOCK_WINDOWS)
    ap.add_argument("--max-blocks", type=int, default=DEFAULT_HISTORY_BLOCKS,
                    help="blocks a history keeps (CaseHistory max_blocks)")  # fmt: skip
    ap.add_argument("--calibration", type=Path, default=None,
                    help="a calibration record (JSON) of an earlier run: not refitted")  # fmt: skip
    ap.add_argument("--repeats", type=int, default=0,
                    help="timed windows of the cost comparison (0: none)")  # fmt: skip
    ap.add_argument("--out", type=Path, default=Path("/tmp/streamed-intervals"))
    args = ap.parse_args()
    from latent_intervals import simulated  # the same cases and seeds

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    model = load_checkpoint(default_checkpoint_path()).model
    pair, block_set = PERTURBATION_SETS["pair"], PERTURBATION_SETS["each+rigid"]
    n = args.block_windows
    if args.calibration is not None:
        cal = Calibration.from_dict(json.loads(args.calibration.read_text()))
    else:
        calib = simulated(args.cycles, 100, args.noise)
        joined = concatenate_batches(list(calib.values()))
        groups = [name for name, b in calib.items() for _ in range(b.batch_size)]
        cal = calibrate(model, joined, groups=groups, perturbations=pair, block_windows=n,
                        cases=groups, dataset_perturbations=block_set)  # fmt: skip
        (args.out / "calibration.json").write_text(json.dumps(cal.to_dict()) + "\n")
    assert cal.dataset is not None and cal.dataset.gates, "the calibration has no case types"
    ckpt = args.out / "wk55-hpinn-calibrated"
    shutil.rmtree(ckpt, ignore_errors=True)
    shutil.copytree(default_checkpoint_path(), ckpt)
    set_uncertainty(ckpt, cal.to_dict())
    pred = Predictor.from_checkpoint(ckpt)
    t_cal = time.perf_counter() - t0
    seeds = [int(x) for x in args.test_seed.split(",") if x.strip()]
    result: dict[str, Any] = {"gates": {SHORT[k]: v for k, v in cal.dataset.gates.items()},
                              "seeds": {}, "calibration_s": t_cal}  # fmt: skip
    lines: list[str] = []
    for seed in seeds:
        test = simulated(args.cycles, seed, args.noise)
        rows: dict[str, dict[str, Any]] = {}
        totals = {k: Tally() for k in ("all", "after", "first_block", "window", "file")}
        for case, batch in test.items():
            s = stream_case(pred, batch, n, args.max_blocks)
            sens = dataset_sensitivities(model, batch, cal.perturbations)
            window = batch_tally(batch_intervals(sens.nominal, sens.sigma, batch, cal,
                                                 rho=sens.rho), batch)  # fmt: skip
            report = dataset_report(model, batch, cal)
            file = batch_tally(report.intervals, batch)
            for key in ("all", "after", "first_block"):
                totals[key].merge(s["tallies"][key])
            totals["window"].merge(window)
            totals["file"].merge(file)
            rows[case] = {
                **{k: s["tallies"][k].report() for k in ("all", "after", "first_block")},
                "window": window.report(),
                "file": file.report(),
                "stream_z": s["final"],
                "stream_kind": s["final_kind"],
                "file_z": {SHORT[k]: v[0].z for k, v in report.case_types.items()},
                "file_kind": {SHORT[k]: v[0].kind for k, v in report.case_types.items()},
                "typed_windows": s["typed_windows"],
                "biased_windows": s["biased_windows"],
                "ms_per_window": s["ms_per_window"],
            }
        rows["all cases"] = {k: t.report() for k, t in totals.items()}
        result["seeds"][seed] = rows
        lines += [f"**Streamed one window per call, with the shovel's history, test seeds "
                  f"{seed}+** (every window counted, the first block's included); coverage / "
                  "mean width at 90 %", "",
                  "| case | streamed F_t | F_n | m_t | per window, no history: F_t | F_n | m_t "
                  "| per file: F_t | F_n | m_t |",
                  "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for case, r in rows.items():
            cells = [_cell(r[k], nm) for k in ("all", "window", "file") for nm in LATENTS]
            lines.append(f"| {case} | " + " | ".join(cells) + " |")
        lines += ["", f"**The same streams split** (seeds {seed}+): the first {n - 1} windows "
                  f"(no whole block yet: per-window intervals) and the windows from the "
                  f"{n}th on (typed); coverage at 90 %", "",
                  "| case | first block: F_t | F_n | m_t | from the block on: F_t | F_n | m_t "
                  "| type at the end (stream / file), F_t | Z (stream / file), F_t "
                  "| windows typed biased: F_t | F_n | m_t |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for case, r in rows.items():
            cells = [f"{r[k][nm]['coverage']:.3f}" for k in ("first_block", "after")
                     for nm in LATENTS]  # fmt: skip
            if "stream_kind" in r:
                cells += [f"{r['stream_kind']['F_t']} / {r['file_kind']['F_t']}",
                          f"{r['stream_z']['F_t']:.3f} / {r['file_z']['F_t']:.3f}"]  # fmt: skip
                cells += [f"{r['biased_windows'][SHORT[nm]]} of {r['typed_windows']}"
                          for nm in LATENTS]  # fmt: skip
            else:
                cells += [""] * 5
            lines.append(f"| {case} | " + " | ".join(cells) + " |")
        agree = all(r["stream_kind"] == r["file_kind"] for c, r in rows.items() if c != "all cases")
        ms = [r["ms_per_window"] for c, r in rows.items() if c != "all cases"]
        lines += ["", f"types at the end of each stream equal the per-file types (F_t, F_n, "
                  f"m_t, all cases): {agree}; streamed call {min(ms):.0f}–{max(ms):.0f} ms "
                  "per window (one thread)", ""]  # fmt: skip
    if args.repeats > 0:
        first = simulated(args.cycles, seeds[0], args.noise)["exact"]
        result["cost"] = cost(pred, first, n, args.repeats)
        lines.append(f"cost of one single-window call (exact, seeds {seeds[0]}+, median of "
                     f"{args.repeats}, one thread): {json.dumps(result['cost'])}")  # fmt: skip
    result["wall_s"] = time.perf_counter() - t0
    (args.out / "streamed_intervals.json").write_text(json.dumps(result, indent=1) + "\n")
    print("\n".join(lines))
    print(f"gates {json.dumps(result['gates'])}; calibration {t_cal:.0f} s; "
          f"wall {result['wall_s']:.0f} s; results: "
          f"{args.out / 'streamed_intervals.json'}")  # fmt: skip


if __name__ == "__main__":
    main()
