"""Pile surfaces in the digging plane and the dig depth (hpinn.planner.surface)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from hpinn.planner import HeightmapSurface, ProfileSurface, SurfaceError, dig_depth


def test_profile_is_linear_between_points_and_flat_beyond_the_ends() -> None:
    s = ProfileSurface.from_points([0.0, 2.0, 4.0], [-1.0, 1.0, 0.0])
    x = torch.tensor([-5.0, 0.0, 1.0, 2.0, 3.0, 4.0, 9.0], dtype=torch.float64)
    assert s.height_at(x).tolist() == [-1.0, -1.0, 0.0, 1.0, 0.5, 0.0, 0.0]


def test_depth_is_max_of_zero_and_surface_minus_tip() -> None:
    s = ProfileSurface.from_points([0.0, 10.0], [0.0, 5.0])
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(-2, 12, 200))
    y = torch.from_numpy(rng.uniform(-2, 6, 200))
    ys = torch.clamp(x, 0.0, 10.0) * 0.5
    assert torch.allclose(dig_depth(s, x, y), torch.clamp(ys - y, min=0.0), rtol=0, atol=1e-12)
    assert bool((dig_depth(s, x, y) >= 0).all())


@pytest.mark.parametrize(
    ("x", "y", "field"),
    [
        ([0.0, 1.0, 1.0], [0.0, 0.0, 0.0], "pile.x[2]"),
        ([0.0, 2.0, 1.0], [0.0, 0.0, 0.0], "pile.x[2]"),
        ([0.0, float("nan")], [0.0, 0.0], "pile.x[1]"),
        ([0.0, 1.0], [0.0, 0.0, 1.0], "pile.y"),
        ([0.0], [0.0], "pile.x"),
    ],
)
def test_bad_profiles_name_the_field(x: list[float], y: list[float], field: str) -> None:
    with pytest.raises(SurfaceError) as err:
        ProfileSurface.from_points(x, y)
    assert err.value.field == field


def test_heightmap_of_a_plane_is_exact_along_any_swing() -> None:
    a, b, c = 0.3, -0.2, -5.0
    x0, z0, dx, dz = -1.0, -20.0, 0.5, 0.5
    xs = x0 + dx * np.arange(60)
    zs = z0 + dz * np.arange(81)
    heights = a * xs[:, None] + b * zs[None, :] + c
    for swing in (0.0, 0.4, -0.7):
        s = HeightmapSurface.from_grid(x0=x0, z0=z0, dx=dx, dz=dz, heights=heights, swing=swing)
        x = torch.linspace(0.0, 20.0, 41, dtype=torch.float64)
        expected = a * x * math.cos(swing) + b * x * math.sin(swing) + c
        assert torch.allclose(s.height_at(x), expected, atol=1e-12)


def test_heightmap_is_flat_beyond_the_grid() -> None:
    heights = [[0.0, 0.0], [2.0, 2.0]]
    s = HeightmapSurface.from_grid(x0=0.0, z0=-1.0, dx=1.0, dz=2.0, heights=heights, swing=0.0)
    x = torch.tensor([-3.0, 0.5, 7.0], dtype=torch.float64)
    assert s.height_at(x).tolist() == [0.0, 1.0, 2.0]


def test_bad_heightmaps_name_the_field() -> None:
    with pytest.raises(SurfaceError) as err:
        HeightmapSurface.from_grid(x0=0, z0=0, dx=1, dz=1, heights=[[0.0, 1.0], [0.0]], swing=0.0)
    assert err.value.field == "pile.heightmap.heights[1]"
    with pytest.raises(SurfaceError) as err:
        HeightmapSurface.from_grid(x0=0, z0=0, dx=0, dz=1, heights=[[0.0] * 2] * 2, swing=0.0)
    assert err.value.field == "pile.heightmap.dx"
    with pytest.raises(SurfaceError) as err:
        HeightmapSurface.from_grid(
            x0=0, z0=0, dx=1, dz=1, heights=[[0.0, float("inf")], [0.0, 0.0]], swing=0.0
        )
    assert err.value.field == "pile.heightmap.heights[0][1]"
