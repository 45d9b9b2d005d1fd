"""Files of the planner: pile surfaces and candidate tables, and a plot of ranked candidates.

* Pile: a CSV profile ``x,y`` (m; a header line is optional), or a heightmap as ``.npz`` with
  arrays ``heights`` (NX, NZ) and scalars ``x0``, ``z0``, ``dx``, ``dz`` (and optionally
  ``swing``, rad), or as ``.npy`` (the heights only; the grid is then given separately).
* Candidates: a table in the dataset layout (conventions §4), Parquet or CSV, one row per sample:
  ``cycle_id``, ``t`` (s, uniform within a cycle) and either joint columns ``psi``, ``r`` or
  tip columns ``tip_x``, ``tip_y``; each cycle is one candidate whose id is its cycle_id.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from hpinn.planner.scoring import Candidate, CandidateScore
from hpinn.planner.surface import HeightmapSurface, ProfileSurface, Surface, SurfaceError

__all__ = ["PlannerFileError", "load_candidates", "load_pile", "plot_candidates"]

_UNIFORM_RTOL = 1e-3


class PlannerFileError(ValueError):
    """A pile or candidates file is unusable (the message names the file and the fix)."""


def load_pile(
    path: str | os.PathLike[str],
    *,
    swing: float | None = None,
    grid: Sequence[float] | None = None,
) -> Surface:
    """Read a pile surface (module docstring).

    Args:
        path: ``.csv`` profile, ``.npz`` or ``.npy`` heightmap.
        swing: swing angle of the digging plane (rad) for a heightmap (overrides an ``.npz``'s).
        grid: ``(x0, z0, dx, dz)`` (m) for a ``.npy`` heightmap.

    Raises:
        PlannerFileError: a bad file, naming it and the field.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix == ".csv":
            table = pa_csv.read_csv(p)
            names = [n.strip().lower() for n in table.column_names]
            if names[:2] == ["x", "y"]:
                x = table.column(0).to_numpy().astype(np.float64)
                y = table.column(1).to_numpy().astype(np.float64)
            else:  # no header: the first line was data
                data = np.loadtxt(p, delimiter=",", dtype=np.float64, ndmin=2)
                x, y = data[:, 0], data[:, 1]
            return ProfileSurface.from_points(x, y)
        if suffix == ".npz":
            with np.load(p) as npz:
                keys = set(npz.files)
                missing = {"heights", "x0", "z0", "dx", "dz"} - keys
                if missing:
                    raise PlannerFileError(f"{p}: the .npz lacks {sorted(missing)}")
                angle = (
                    swing
                    if swing is not None
                    else (float(npz["swing"]) if "swing" in keys else None)
                )
                if angle is None:
                    raise PlannerFileError(f"{p}: give the swing angle (rad): --swing")
                return HeightmapSurface.from_grid(
                    x0=float(npz["x0"]),
                    z0=float(npz["z0"]),
                    dx=float(npz["dx"]),
                    dz=float(npz["dz"]),
                    heights=np.asarray(npz["heights"], dtype=np.float64),
                    swing=angle,
                )
        if suffix == ".npy":
            if grid is None or len(grid) != 4:
                raise PlannerFileError(f"{p}: a .npy heightmap needs the grid x0,z0,dx,dz (m)")
            if swing is None:
                raise PlannerFileError(f"{p}: give the swing angle (rad): --swing")
            x0, z0, dx, dz = (float(v) for v in grid)
            heights = np.asarray(np.load(p), dtype=np.float64)
            return HeightmapSurface.from_grid(
                x0=x0, z0=z0, dx=dx, dz=dz, heights=heights, swing=swing
            )
    except SurfaceError as exc:
        raise PlannerFileError(f"{p}: {exc}") from exc
    except (OSError, ValueError, pa.ArrowInvalid) as exc:
        if isinstance(exc, PlannerFileError):
            raise
        raise PlannerFileError(f"{p}: cannot read the pile ({exc})") from exc
    raise PlannerFileError(f"{p}: unknown pile file type {suffix!r}: use .csv, .npz or .npy")


def load_candidates(path: str | os.PathLike[str]) -> list[Candidate]:
    """Read a candidates table (module docstring), one candidate per ``cycle_id``.

    Raises:
        PlannerFileError: unreadable file, missing columns, non-uniform ``t``.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    try:
        if suffix == ".parquet":
            table = pq.read_table(p)
        elif suffix == ".csv":
            table = pa_csv.read_csv(p)
        else:
            raise PlannerFileError(f"{p}: unknown table type {suffix!r}: use .parquet or .csv")
    except (OSError, pa.ArrowInvalid) as exc:
        raise PlannerFileError(f"{p}: cannot read the table ({exc})") from exc
    names = set(table.column_names)
    for needed in ("cycle_id", "t"):
        if needed not in names:
            raise PlannerFileError(f"{p}: column {needed!r} is missing")
    if {"psi", "r"} <= names:
        pair = ("psi", "r")
    elif {"tip_x", "tip_y"} <= names:
        pair = ("tip_x", "tip_y")
    else:
        raise PlannerFileError(f"{p}: give joint columns psi, r or tip columns tip_x, tip_y")
    ids = np.asarray(table.column("cycle_id").to_pylist()).astype(str)
    t = table.column("t").to_numpy().astype(np.float64)
    a = table.column(pair[0]).to_numpy().astype(np.float64)
    b = table.column(pair[1]).to_numpy().astype(np.float64)
    out: list[Candidate] = []
    order: dict[str, list[int]] = {}
    for i, cid in enumerate(ids.tolist()):
        order.setdefault(cid, []).append(i)
    for cid, rows in order.items():
        idx = np.asarray(rows)
        times = t[idx]
        steps = np.diff(times)
        if steps.size == 0 or np.any(steps <= 0):
            raise PlannerFileError(f"{p}: cycle {cid!r}: t must increase strictly")
        dt = float(steps.mean())
        if np.max(np.abs(steps - dt)) > _UNIFORM_RTOL * dt or not math.isfinite(dt):
            raise PlannerFileError(f"{p}: cycle {cid!r}: t must be uniformly sampled")
        values = {pair[0]: a[idx], pair[1]: b[idx]}
        out.append(Candidate(id=cid, dt=dt, **values))
    return out


def plot_candidates(
    surface: Surface,
    scores: Sequence[CandidateScore],
    ranking: Sequence[str],
    out: str | os.PathLike[str],
    *,
    best: int = 5,
    others: Sequence[CandidateScore] = (),
    title: str = "",
) -> Path:
    """Plot the tip paths of the ``best`` ranked candidates (and ``others`` in grey) over the
    pile; writes ``out`` (PNG) and returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    by_id = {s.id: s for s in scores}
    chosen = [by_id[i] for i in ranking[:best]]
    xs = [float(v) for s in (*chosen, *others) for v in s.array("tip_x")]
    lo, hi = (min(xs) - 2.0, max(xs) + 2.0) if xs else (0.0, 20.0)
    grid = torch.linspace(lo, hi, 400, dtype=torch.float64)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    ax.fill_between(
        grid.numpy(),
        surface.height_at(grid).numpy(),
        -100.0,
        color="#c8b08a",
        alpha=0.6,
        label="pile",
    )
    for s in others:
        ax.plot(s.array("tip_x"), s.array("tip_y"), color="0.7", lw=0.6)
    for k, s in enumerate(chosen):
        label = f"#{k + 1} {s.id}: "
        label += f"{s.energy_per_tonne / 1e3:.0f} kJ/t" if s.energy_per_tonne is not None else "n/a"
        label += f", {s.payload / 1e3:.1f} t" + ("" if s.feasible else " (infeasible)")
        ax.plot(s.array("tip_x"), s.array("tip_y"), lw=2.0 if k == 0 else 1.2, label=label)
    ys = [float(v) for s in (*chosen, *others) for v in s.array("tip_y")]
    if ys:
        ax.set_ylim(min(ys) - 1.0, max(ys) + 2.0)
    ax.set_xlim(lo, hi)
    ax.set_xlabel("x (m, toward the bank)")
    ax.set_ylabel("y (m, up from the crowd-gear axis)")
    ax.set_title(title or "Ranked dig trajectories (tip paths)")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_aspect("equal", adjustable="box")
    fig.tight_layout()
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
