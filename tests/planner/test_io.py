"""Planner files: piles (CSV, .npz, .npy) and candidate tables (hpinn.planner.io)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from hpinn.planner.io import PlannerFileError, load_candidates, load_pile


def test_csv_profile_with_and_without_header(tmp_path: Path) -> None:
    for text in ("x,y\n0,1\n2,3\n", "0,1\n2,3\n"):
        path = tmp_path / "p.csv"
        path.write_text(text)
        s = load_pile(path)
        assert s.height_at(torch.tensor([1.0], dtype=torch.float64)).tolist() == [2.0]


def test_npz_and_npy_heightmaps(tmp_path: Path) -> None:
    heights = np.add.outer(np.arange(5.0), np.zeros(4))  # y = X on a 1 m grid from X = 0
    np.savez(tmp_path / "h.npz", heights=heights, x0=0.0, z0=-2.0, dx=1.0, dz=1.0, swing=0.0)
    s = load_pile(tmp_path / "h.npz")
    assert s.height_at(torch.tensor([2.5], dtype=torch.float64)).tolist() == [2.5]
    np.save(tmp_path / "h.npy", heights)
    with pytest.raises(PlannerFileError, match="grid"):
        load_pile(tmp_path / "h.npy", swing=0.0)
    s = load_pile(tmp_path / "h.npy", swing=0.0, grid=(0.0, -2.0, 1.0, 1.0))
    assert s.height_at(torch.tensor([3.0], dtype=torch.float64)).tolist() == [3.0]
    np.savez(tmp_path / "noswing.npz", heights=heights, x0=0.0, z0=-2.0, dx=1.0, dz=1.0)
    with pytest.raises(PlannerFileError, match="swing"):
        load_pile(tmp_path / "noswing.npz")


def test_candidates_in_the_dataset_layout(tmp_path: Path) -> None:
    t = np.arange(5) * 0.2
    table = pa.table(
        {
            "cycle_id": [7] * 5 + [8] * 5,
            "t": np.concatenate([t, t]),
            "psi": np.linspace(0.1, 0.5, 10),
            "r": np.linspace(9.0, 10.0, 10),
        }
    )
    pq.write_table(table, tmp_path / "c.parquet")
    cands = load_candidates(tmp_path / "c.parquet")
    assert [c.id for c in cands] == ["7", "8"]
    assert cands[0].dt == pytest.approx(0.2)
    assert np.allclose(np.asarray(cands[1].r), np.linspace(9.0, 10.0, 10)[5:])
    bad = table.set_column(1, "t", pa.array(np.concatenate([t, t[::-1]])))
    pq.write_table(bad, tmp_path / "bad.parquet")
    with pytest.raises(PlannerFileError, match="'8'"):
        load_candidates(tmp_path / "bad.parquet")
