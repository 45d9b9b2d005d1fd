"""Hand-made long-form tables for the loader tests (no simulator involved)."""

from __future__ import annotations

from typing import Any

import numpy as np


def make_columns(
    lengths: tuple[int, ...] = (5, 7, 4),
    dts: tuple[float, ...] = (0.1, 0.05, 0.2),
    *,
    ids: tuple[Any, ...] | None = None,
    derivatives: bool = True,
    forces: bool = True,
    latent: bool = True,
) -> dict[str, np.ndarray]:
    """Cycles whose positions are quadratics in t, so their derivatives are known exactly.

    psi = 0.4 + 0.1 (c+1) t + 0.02 t², r = 9 + 0.3 t − 0.05 (c+1) t² for cycle c.
    """
    ids = ids if ids is not None else tuple(range(len(lengths)))
    cols: dict[str, list[np.ndarray]] = {}

    def add(name: str, value: np.ndarray) -> None:
        cols.setdefault(name, []).append(value)

    for c, (n, dt, cid) in enumerate(zip(lengths, dts, ids, strict=True)):
        t = 1.0 + dt * np.arange(n)
        k = c + 1.0
        add("cycle_id", np.array([cid] * n))
        add("t", t)
        add("psi", 0.4 + 0.1 * k * t + 0.02 * t**2)
        add("r", 9.0 + 0.3 * t - 0.05 * k * t**2)
        if derivatives:
            add("psi_dot", 0.1 * k + 0.04 * t)
            add("r_dot", 0.3 - 0.1 * k * t)
            add("psi_ddot", np.full(n, 0.04))
            add("r_ddot", np.full(n, -0.1 * k))
        add("depth", np.linspace(0.0, 1.0, n))
        if forces:
            add("hoist_force", 1e6 + 1e4 * t)
            add("crowd_force", -2e5 + 1e3 * t)
        if latent:
            add("tangential_resistance", 1e5 * np.linspace(0.0, 1.0, n))
            add("normal_resistance", 4e4 * np.linspace(0.0, 1.0, n))
            add("loaded_mass", 1e4 * np.arange(n, dtype=float))
    return {k: np.concatenate(v) for k, v in cols.items()}
