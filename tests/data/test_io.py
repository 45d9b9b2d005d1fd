"""Round trips, batching, splits and derivative filling of hpinn.data."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from hpinn.data import (
    META_KEY,
    Dataset,
    DatasetError,
    DatasetMeta,
    Split,
    load_dataset,
    make_split,
    sidecar_path,
    write_dataset,
)
from tests.data._tables import make_columns


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_round_trip_preserves_data_and_metadata(
    tmp_path: Path, columns: dict[str, np.ndarray], meta: DatasetMeta, suffix: str
) -> None:
    original = Dataset.from_frame(columns, meta)
    path = write_dataset(original, tmp_path / f"d{suffix}")
    loaded = load_dataset(path)
    assert loaded.meta == original.meta
    assert loaded.cycle_ids == ("0", "1", "2")
    assert loaded.columns == original.columns
    for name in original.columns:
        np.testing.assert_array_equal(loaded.column(name), original.column(name), err_msg=name)
    assert loaded.fingerprint == original.fingerprint
    assert loaded.computed_columns == frozenset()
    if suffix == ".csv":
        side = json.loads(sidecar_path(path).read_text())
        assert side["shovel"]["name"] == "wk55"
        assert side["split"] == {"train": ["0", "2"], "test": ["1"]}
    else:
        raw = pq.read_schema(path).metadata[META_KEY.encode()]
        assert json.loads(raw)["noise"] == 0.05


def test_parquet_and_csv_give_the_same_fingerprint(
    tmp_path: Path, columns: dict[str, np.ndarray], meta: DatasetMeta
) -> None:
    data = Dataset.from_frame(columns, meta)
    a = load_dataset(write_dataset(data, tmp_path / "a.parquet"))
    b = load_dataset(write_dataset(data, tmp_path / "b.csv"))
    assert a.fingerprint == b.fingerprint


def test_fingerprint_changes_with_one_value_and_with_metadata(
    columns: dict[str, np.ndarray], meta: DatasetMeta
) -> None:
    base = Dataset.from_frame(columns, meta).fingerprint
    changed = dict(columns)
    changed["hoist_force"] = columns["hoist_force"].copy()
    changed["hoist_force"][3] += 1e-6
    assert Dataset.from_frame(changed, meta).fingerprint != base
    assert Dataset.from_frame(columns, replace(meta, seed=8)).fingerprint != base


def test_writing_is_deterministic(
    tmp_path: Path, columns: dict[str, np.ndarray], meta: DatasetMeta
) -> None:
    for suffix in (".parquet", ".csv"):
        a = write_dataset(columns, tmp_path / f"a{suffix}", meta).read_bytes()
        b = write_dataset(columns, tmp_path / f"b{suffix}", meta).read_bytes()
        assert a == b


def test_string_cycle_ids_round_trip(tmp_path: Path, meta: DatasetMeta) -> None:
    cols = make_columns(ids=("dig-a", "dig-b", "007"))
    m = replace(meta, split=Split(train=("dig-a", "007"), test=("dig-b",)))
    for suffix in (".parquet", ".csv"):
        loaded = load_dataset(write_dataset(cols, tmp_path / f"s{suffix}", m))
        assert loaded.cycle_ids == ("dig-a", "dig-b", "007")
        assert loaded.train_test().test.cycle_ids == ("dig-b",)


def test_rows_are_grouped_by_cycle_in_order_of_appearance(meta: DatasetMeta) -> None:
    cols = make_columns(lengths=(3, 3), dts=(0.1, 0.1), ids=(5, 2))
    order = np.array([0, 3, 1, 4, 2, 5])  # interleave the two cycles' rows
    shuffled = {k: v[order] for k, v in cols.items()}
    data = Dataset.from_frame(shuffled, replace(meta, split=None))
    assert data.cycle_ids == ("5", "2")
    np.testing.assert_array_equal(data.cycle("2")["t"], cols["t"][3:])


def test_missing_derivatives_are_computed_exactly_for_quadratics(
    tmp_path: Path, meta: DatasetMeta
) -> None:
    full = make_columns()
    bare = make_columns(derivatives=False)
    path = write_dataset(bare, tmp_path / "bare.csv", meta)
    data = load_dataset(path)
    assert data.computed_columns == {"psi_dot", "r_dot", "psi_ddot", "r_ddot"}
    for name in ("psi_dot", "r_dot", "psi_ddot", "r_ddot"):
        np.testing.assert_allclose(data.column(name), full[name], rtol=1e-9, atol=1e-9)
    # the computed columns are not written back unless asked for
    again = load_dataset(write_dataset(data, tmp_path / "again.parquet"))
    assert again.computed_columns == data.computed_columns
    assert again.fingerprint == data.fingerprint


def test_only_the_absent_derivatives_are_computed(meta: DatasetMeta) -> None:
    cols = make_columns()
    given = cols["r_dot"].copy()
    given[0] += 1.0  # a value the differentiator would never produce
    cols["r_dot"] = given
    del cols["psi_ddot"]
    data = Dataset.from_frame(cols, meta)
    assert data.computed_columns == {"psi_ddot"}
    np.testing.assert_array_equal(data.column("r_dot"), given)


def test_to_batch_pads_and_masks_variable_lengths(
    columns: dict[str, np.ndarray], meta: DatasetMeta
) -> None:
    data = Dataset.from_frame(columns, meta)
    batch = data.to_batch(dtype=torch.float64)
    assert batch.q.shape == (3, 7, 2)
    assert batch.mask.sum(dim=1).tolist() == [5, 7, 4]
    torch.testing.assert_close(batch.dt, torch.tensor([0.1, 0.05, 0.2], dtype=torch.float64))
    first = data.cycle("0")
    np.testing.assert_array_equal(batch.q[0, :5, 0].numpy(), first["psi"])
    # padding repeats the last real sample
    assert torch.all(batch.q[0, 5:, 1] == batch.q[0, 4, 1])
    assert batch.motor_forces is not None and batch.motor_forces.shape == (3, 7, 2)
    assert batch.normal_resistance is not None
    assert batch.clean_motor_forces is None  # no *_clean columns in this table
    assert batch.cycle_ids == ("0", "1", "2")
    sub = data.to_batch(["2", 0])
    assert sub.cycle_ids == ("2", "0") and sub.q.dtype == torch.float32
    assert sub.q.shape == (2, 5, 2)


def test_to_batch_without_forces_or_latents(meta: DatasetMeta) -> None:
    data = Dataset.from_frame(make_columns(forces=False, latent=False), meta)
    batch = data.to_batch()
    assert batch.motor_forces is None and batch.loaded_mass is None
    assert not data.has_forces and not data.is_synthetic


def test_train_test_honours_the_recorded_split(
    columns: dict[str, np.ndarray], meta: DatasetMeta
) -> None:
    data = Dataset.from_frame(columns, meta)
    parts = data.train_test(test_fraction=0.9, seed=123)  # ignored: a split is recorded
    assert parts.train.cycle_ids == ("0", "2")
    assert parts.test.cycle_ids == ("1",)
    assert parts.train.meta.split == Split(train=("0", "2"), test=())
    np.testing.assert_array_equal(parts.test.cycle("1")["r"], data.cycle("1")["r"])


def test_train_test_draws_a_split_when_none_is_recorded(meta: DatasetMeta) -> None:
    cols = make_columns(lengths=(3,) * 10, dts=(0.1,) * 10)
    data = Dataset.from_frame(cols, replace(meta, split=None))
    parts = data.train_test(test_fraction=0.3, seed=4)
    assert parts.train.n_cycles == 7 and parts.test.n_cycles == 3
    assert set(parts.train.cycle_ids).isdisjoint(parts.test.cycle_ids)
    assert data.train_test(test_fraction=0.3, seed=4).test.cycle_ids == parts.test.cycle_ids


def test_make_split_is_seeded_and_sized() -> None:
    ids = [str(i) for i in range(1000)]
    a = make_split(ids, 0.2, 0)
    assert (len(a.train), len(a.test)) == (800, 200)
    assert a == make_split(ids, 0.2, 0)
    assert a != make_split(ids, 0.2, 1)
    assert sorted(a.train + a.test, key=int) == ids
    with pytest.raises(ValueError, match="test_fraction"):
        make_split(ids, 1.0, 0)


def test_write_refuses_a_table_without_meta_or_with_bad_rows(
    tmp_path: Path, columns: dict[str, np.ndarray], meta: DatasetMeta
) -> None:
    with pytest.raises(DatasetError, match="needs `meta`"):
        write_dataset(columns, tmp_path / "x.parquet")
    bad = dict(columns)
    bad["depth"] = columns["depth"].copy()
    bad["depth"][2] = -0.5
    with pytest.raises(DatasetError, match="column 'depth', row 2"):
        write_dataset(bad, tmp_path / "x.parquet", meta)
    assert not (tmp_path / "x.parquet").exists()
    with pytest.raises(DatasetError, match=r"unsupported file type '\.xlsx'"):
        write_dataset(columns, tmp_path / "x.xlsx", meta)


def _customer_meta(dt: float | None) -> DatasetMeta:
    """A customer's own shovel and material: nothing shipped, no WK-55 number, no drive limits."""
    from hpinn.physics.config import MaterialConfig, ShovelConfig

    shovel = ShovelConfig.from_dict(
        {
            "name": "customer-p&h-2300",
            "handle_mass": 21_500.0,
            "handle_length": 10.4,
            "dipper_mass": 38_000.0,
            "dipper_length": 2.6,
            "dipper_width": 3.1,
            "dipper_capacity": 18.5,
            "sheave_x": 8.1,
            "sheave_y": 9.3,
            "gravity": 9.80665,
        },
        source="customer.json",
    )
    material = MaterialConfig.from_dict(
        {
            "name": "wet-overburden",
            "density": 2_050.0,
            "cohesion": 22_000.0,
            "internal_friction_deg": 28.0,
            "external_friction_deg": 17.0,
            "cutting_angle_deg": 52.0,
        },
        source="customer.json",
    )
    return DatasetMeta(shovel=shovel, material=material, dt=dt)


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
@pytest.mark.parametrize(
    ("lengths", "dts"),
    [((40, 9, 173), (0.05, 0.05, 0.05)), ((12, 301, 5), (0.2, 0.02, 0.5))],
    ids=["one-dt-any-length", "each-cycle-its-own-dt"],
)
def test_customer_shovel_and_any_cycle_length_and_dt_load(
    tmp_path: Path, suffix: str, lengths: tuple[int, ...], dts: tuple[float, ...]
) -> None:
    """Measured data of the customer's own machine: the config travels in the metadata.

    The loader takes the full shovel and material objects (not only shipped names), cycles of
    any length and any sampling interval, and fills the derivative columns from the positions
    cycle by cycle with each cycle's own interval (positions are quadratics in t, so the
    central differences are exact).
    """
    dt = dts[0] if len(set(dts)) == 1 else None
    meta = _customer_meta(dt)
    columns = make_columns(lengths, dts, derivatives=False, latent=False)
    path = tmp_path / f"customer{suffix}"
    pq_or_csv = write_dataset(columns, path, meta)
    loaded = load_dataset(pq_or_csv)
    assert loaded.meta.shovel == meta.shovel  # every number as given, name included
    assert loaded.meta.shovel.hoist_force_max is None
    assert loaded.meta.material.to_dict() == pytest.approx(meta.material.to_dict())
    assert loaded.meta.material.name == "wet-overburden"
    assert loaded.meta.dt == dt
    assert loaded.cycle_lengths().tolist() == list(lengths)
    np.testing.assert_allclose(loaded.cycle_dts(), dts, rtol=1e-12)
    assert loaded.computed_columns == {"psi_dot", "r_dot", "psi_ddot", "r_ddot"}
    for c, cycle in enumerate(loaded.cycles()):
        k = c + 1.0
        t = cycle["t"]
        np.testing.assert_allclose(cycle["psi_dot"], 0.1 * k + 0.04 * t, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(cycle["r_ddot"], np.full_like(t, -0.1 * k), atol=1e-7)
    batch = loaded.to_batch(dtype=torch.float64)
    assert batch.q.shape == (3, max(lengths), 2)
    torch.testing.assert_close(batch.dt, torch.tensor(dts, dtype=torch.float64))


def test_customer_config_errors_in_metadata_name_the_key_and_unit(tmp_path: Path) -> None:
    obj = json.loads(_customer_meta(0.05).to_json())
    obj["shovel"]["dipper_width"] = -3.1
    path = tmp_path / "bad-customer.parquet"
    table = Dataset.from_frame(make_columns((5, 5), (0.05, 0.05)), _customer_meta(0.05)).to_table()
    pq.write_table(table.replace_schema_metadata({META_KEY: json.dumps(obj)}), path)
    with pytest.raises(DatasetError) as info:
        load_dataset(path)
    assert str(info.value) == (
        f"{path}: metadata 'hpinn.shovel': key 'dipper_width': must be > 0 m, got -3.1"
    )
