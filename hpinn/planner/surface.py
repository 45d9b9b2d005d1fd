"""Ore-pile surfaces in the digging plane and the dig depth below them (conventions §1, §2).

Frame of conventions §2: origin at the crowd-gear axis O, x horizontal toward the bank, y up (m).
A surface is anything with ``height_at(x) -> y_s(x)`` (the :class:`Surface` protocol; the
simulator's ``hpinn.simulate.PileSurface`` of one cycle qualifies too). The dig depth of a tip
at (x, y) is

    d = max(0, y_s(x) − y)                                          (m, conventions §1)

zero out of the pile (above the surface).

Two surfaces a scanner delivers:

* :class:`ProfileSurface`: points (x_k, y_k) of the pile's profile in the digging plane, x
  strictly increasing, linear between points and flat beyond both ends
  (y_s(x) = y_0 for x ≤ x_0, y_s(x) = y_{K−1} for x ≥ x_{K−1}).
* :class:`HeightmapSurface`: a 3D scan as a regular grid of heights (y, m) over the ground
  plane, heights[i][j] at X = x0 + i·dx (forward at swing 0), Z = z0 + j·dz (to the left),
  sampled bilinearly along the digging plane at the swing angle θ (rad, positive to the left):
  the plane's point at horizontal distance x from O lies at (X, Z) = (x cos θ, x sin θ).
  Assumption: the swing axis is the vertical through O (the crowd-gear axis' horizontal
  offset from the swing axis is neglected; shift x0 by it if it matters), and heights are
  measured in the frame of O (y up from O). Beyond the grid the edge values hold (flat).

Both are differentiable in x (piecewise linear / bilinear), so the optimiser's gradients flow
through the depth.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from hpinn.planner.arrays import ArrayError, finite_1d

__all__ = [
    "HeightmapSurface",
    "ProfileSurface",
    "Surface",
    "SurfaceError",
    "dig_depth",
]


class SurfaceError(ValueError):
    """A pile description is unusable; ``field`` names the offending field (``pile.x[3]``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.detail = message


@runtime_checkable
class Surface(Protocol):
    """A pile surface in the digging plane: y_s(x) (m) at abscissae x (m), any shape."""

    def height_at(self, x: Tensor) -> Tensor: ...


def dig_depth(surface: Surface, x: Tensor, y: Tensor) -> Tensor:
    """Dig depth d = max(0, y_s(x) − y) (m) of tips at (x, y) (m) (conventions §1), shape of
    ``x``."""
    return torch.clamp(surface.height_at(x) - y, min=0.0)


def _finite_1d(values: Sequence[float] | np.ndarray, field: str) -> np.ndarray:
    try:
        return finite_1d(values, field)
    except ArrayError as exc:
        raise SurfaceError(exc.where, exc.detail) from exc


@dataclass(frozen=True)
class ProfileSurface:
    """Piecewise-linear pile profile, flat beyond both ends (module docstring).

    Build it with :meth:`from_points` (validates). Attributes are float64 tensors ``(K,)``.
    """

    x: Tensor
    y: Tensor

    @classmethod
    def from_points(
        cls,
        x: Sequence[float] | np.ndarray,
        y: Sequence[float] | np.ndarray,
        *,
        field: str = "pile",
    ) -> ProfileSurface:
        """Validate and build.

        Raises:
            SurfaceError: fewer than 2 points, lengths differ, a non-finite value, or x not
                strictly increasing (naming ``<field>.x[i]``).
        """
        xs = _finite_1d(x, f"{field}.x")
        ys = _finite_1d(y, f"{field}.y")
        if xs.shape[0] < 2:
            raise SurfaceError(f"{field}.x", f"needs at least 2 points, got {xs.shape[0]}")
        if ys.shape[0] != xs.shape[0]:
            raise SurfaceError(
                f"{field}.y", f"has {ys.shape[0]} points but x has {xs.shape[0]}; give one y per x"
            )
        steps = np.diff(xs)
        bad = np.flatnonzero(steps <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise SurfaceError(
                f"{field}.x[{i}]",
                f"x must increase strictly: x[{i}] = {xs[i]} m after x[{i - 1}] = {xs[i - 1]} m",
            )
        return cls(
            x=torch.from_numpy(np.ascontiguousarray(xs)),
            y=torch.from_numpy(np.ascontiguousarray(ys)),
        )

    def height_at(self, x: Tensor) -> Tensor:
        """y_s(x) (m), linear between the points, flat beyond the ends; shape of ``x``."""
        px = self.x.to(dtype=x.dtype, device=x.device)
        py = self.y.to(dtype=x.dtype, device=x.device)
        xc = torch.clamp(x, min=px[0], max=px[-1])
        k = torch.clamp(
            torch.searchsorted(px, xc.detach().contiguous(), right=True) - 1, 0, px.shape[0] - 2
        )
        x0, x1 = px[k], px[k + 1]
        w = (xc - x0) / (x1 - x0)
        return py[k] + w * (py[k + 1] - py[k])


@dataclass(frozen=True)
class HeightmapSurface:
    """A gridded 3D scan sampled bilinearly along the digging plane (module docstring).

    Attributes:
        x0, z0: ground coordinates of ``heights[0][0]`` (m).
        dx, dz: grid spacing along X and Z (m, > 0).
        heights: ``(NX, NZ)`` float64 heights y (m), NX, NZ ≥ 2.
        swing: θ, the digging plane's swing angle (rad), X toward the bank at θ = 0.
    """

    x0: float
    z0: float
    dx: float
    dz: float
    heights: Tensor
    swing: float

    @classmethod
    def from_grid(
        cls,
        *,
        x0: float,
        z0: float,
        dx: float,
        dz: float,
        heights: Sequence[Sequence[float]] | np.ndarray,
        swing: float,
        field: str = "pile",
    ) -> HeightmapSurface:
        """Validate and build.

        Raises:
            SurfaceError: a non-finite number, non-positive spacing, ragged or too small
                grid (naming ``<field>.heightmap.heights[i]`` etc.).
        """
        where = f"{field}.heightmap"
        for name, value in (("x0", x0), ("z0", z0), ("dx", dx), ("dz", dz)):
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise SurfaceError(
                    f"{where}.{name}", f"must be a finite number of m, got {value!r}"
                )
        for name, value in (("dx", dx), ("dz", dz)):
            if value <= 0:
                raise SurfaceError(f"{where}.{name}", f"grid spacing must be > 0 m, got {value}")
        if not isinstance(swing, int | float) or not math.isfinite(swing):
            raise SurfaceError(f"{field}.swing", f"must be a finite angle in rad, got {swing!r}")
        if isinstance(heights, np.ndarray):
            grid = np.asarray(heights, dtype=np.float64)
        else:
            rows = list(heights)
            lengths = {len(row) for row in rows}
            if len(lengths) > 1:
                first = len(rows[0])
                i = next(k for k, row in enumerate(rows) if len(row) != first)
                raise SurfaceError(
                    f"{where}.heights[{i}]",
                    f"has {len(rows[i])} values but heights[0] has {first}: the grid must be "
                    "rectangular",
                )
            grid = np.asarray(rows, dtype=np.float64)
        if grid.ndim != 2 or grid.shape[0] < 2 or grid.shape[1] < 2:
            raise SurfaceError(
                f"{where}.heights", f"must be a 2-D grid of at least 2×2 heights, got {grid.shape}"
            )
        bad = np.argwhere(~np.isfinite(grid))
        if bad.size:
            i, j = (int(v) for v in bad[0])
            raise SurfaceError(f"{where}.heights[{i}][{j}]", f"is {grid[i, j]}; must be finite")
        return cls(
            x0=float(x0),
            z0=float(z0),
            dx=float(dx),
            dz=float(dz),
            heights=torch.from_numpy(np.ascontiguousarray(grid)),
            swing=float(swing),
        )

    def height_at(self, x: Tensor) -> Tensor:
        """y_s(x) (m): bilinear interpolation of the grid at (x cos θ, x sin θ); shape of ``x``."""
        h = self.heights.to(dtype=x.dtype, device=x.device)
        nx, nz = h.shape
        gi = torch.clamp((x * math.cos(self.swing) - self.x0) / self.dx, 0.0, nx - 1.0)
        gj = torch.clamp((x * math.sin(self.swing) - self.z0) / self.dz, 0.0, nz - 1.0)
        i0 = torch.clamp(gi.detach().floor().long(), 0, nx - 2)
        j0 = torch.clamp(gj.detach().floor().long(), 0, nz - 2)
        fi, fj = gi - i0, gj - j0
        return (
            h[i0, j0] * (1 - fi) * (1 - fj)
            + h[i0 + 1, j0] * fi * (1 - fj)
            + h[i0, j0 + 1] * (1 - fi) * fj
            + h[i0 + 1, j0 + 1] * fi * fj
        )
