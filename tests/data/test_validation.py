"""The loader rejects each kind of bad file with a message naming file, column, row and fix."""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from hpinn.data import META_KEY, Dataset, DatasetError, DatasetMeta, load_dataset, write_dataset
from tests.data._tables import make_columns

Edit = Callable[[dict[str, np.ndarray]], None]


def _set(column: str, row: int, value: float) -> Edit:
    def edit(cols: dict[str, np.ndarray]) -> None:
        cols[column] = cols[column].astype(float).copy()
        cols[column][row] = value

    return edit


def _drop(column: str) -> Edit:
    def edit(cols: dict[str, np.ndarray]) -> None:
        del cols[column]

    return edit


def _write_raw(path: Path, cols: dict[str, np.ndarray], meta: DatasetMeta) -> None:
    """Write without validation (what a third-party tool might produce)."""
    table = pa.table(cols)
    if path.suffix == ".csv":
        import pyarrow.csv as pa_csv

        pa_csv.write_csv(table, path)
        path.with_name(path.name + ".meta.json").write_text(meta.to_json())
    else:
        pq.write_table(table.replace_schema_metadata({META_KEY: meta.to_json()}), path)


def _expect(path: Path, *fragments: str) -> None:
    with pytest.raises(DatasetError) as info:
        load_dataset(path)
    message = str(info.value)
    assert message.startswith(str(path)), message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"


# Rows: cycle 0 holds rows 0-4, cycle 1 rows 5-11, cycle 2 rows 12-15 (lengths 5, 7, 4).
CASES: list[tuple[str, Edit, tuple[str, ...], tuple[str, ...]]] = [
    ("nan", _set("psi", 6, np.nan), ("column 'psi'", "row 6"), ("line 8",)),
    ("inf", _set("hoist_force", 13, np.inf), ("column 'hoist_force'", "row 13", "finite"), ()),
    ("negative depth", _set("depth", 9, -0.01), ("column 'depth'", "row 9", ">= 0"), ()),
    (
        "non-monotonic t",
        _set("t", 7, 1.0),
        ("column 't'", "row 7", "does not increase", "sort the rows"),
        ("line 9",),
    ),
    ("uneven t", _set("t", 3, 1.31), ("column 't'", "row 3", "uniform"), ()),
    (
        "missing column",
        _drop("r"),
        ("missing required column(s) 'r'",),
        (),
    ),
    ("half the forces", _drop("crowd_force"), ("'hoist_force' is present", "'crowd_force'"), ()),
]


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
@pytest.mark.parametrize(
    ("name", "edit", "fragments", "csv_fragments"), CASES, ids=[c[0] for c in CASES]
)
def test_bad_values_are_rejected(
    tmp_path: Path,
    meta: DatasetMeta,
    suffix: str,
    name: str,
    edit: Edit,
    fragments: tuple[str, ...],
    csv_fragments: tuple[str, ...],
) -> None:
    cols = make_columns()
    edit(cols)
    path = tmp_path / f"bad{suffix}"
    _write_raw(path, cols, meta)
    _expect(path, *fragments, *(csv_fragments if suffix == ".csv" else ()))


def test_too_short_cycle(tmp_path: Path, meta: DatasetMeta) -> None:
    cols = make_columns(lengths=(5, 2, 4))
    path = tmp_path / "short.parquet"
    _write_raw(path, cols, meta)
    _expect(path, "column 'cycle_id'", "row 5", "cycle '1' has 2 sample(s)", "at least 3")


def test_text_in_a_numeric_csv_column(tmp_path: Path, meta: DatasetMeta) -> None:
    path = tmp_path / "text.csv"
    write_dataset(make_columns(), path, meta)
    lines = path.read_text().splitlines()
    header = lines[0].replace('"', "").split(",")
    fields = lines[4].split(",")  # row 3
    fields[header.index("r")] = "oops"
    lines[4] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    _expect(path, "column 'r'", "row 3 (line 5)", "'oops'", "not a number")


def test_empty_csv_field(tmp_path: Path, meta: DatasetMeta) -> None:
    path = tmp_path / "empty.csv"
    write_dataset(make_columns(), path, meta)
    lines = path.read_text().splitlines()
    header = lines[0].replace('"', "").split(",")
    fields = lines[11].split(",")  # row 10
    fields[header.index("depth")] = ""
    lines[11] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    _expect(path, "column 'depth'", "row 10 (line 12)", "empty")


def test_wrong_dtype_in_parquet(tmp_path: Path, meta: DatasetMeta) -> None:
    cols: dict[str, object] = dict(make_columns())
    cols["psi"] = [str(v) for v in np.asarray(cols["psi"])]
    path = tmp_path / "dtype.parquet"
    pq.write_table(pa.table(cols).replace_schema_metadata({META_KEY: meta.to_json()}), path)
    _expect(path, "column 'psi'", "stored as text")
    cols = dict(make_columns())
    cols["cycle_id"] = np.asarray(cols["cycle_id"], dtype=float)
    pq.write_table(pa.table(cols).replace_schema_metadata({META_KEY: meta.to_json()}), path)
    _expect(path, "column 'cycle_id'", "integers or strings")


def test_missing_metadata(tmp_path: Path, meta: DatasetMeta) -> None:
    path = tmp_path / "nometa.parquet"
    pq.write_table(pa.table(make_columns()), path)
    _expect(path, f"no '{META_KEY}' entry")
    csv = tmp_path / "nometa.csv"
    write_dataset(make_columns(), csv, meta)
    csv.with_name(csv.name + ".meta.json").unlink()
    _expect(csv, "nometa.csv.meta.json not found")


def _meta_case(
    tmp_path: Path, meta: DatasetMeta, change: Callable[[dict[str, object]], None]
) -> Path:
    obj = json.loads(meta.to_json())
    change(obj)
    path = tmp_path / "m.parquet"
    table = pa.table(make_columns()).replace_schema_metadata({META_KEY: json.dumps(obj)})
    pq.write_table(table, path)
    return path


@pytest.mark.parametrize(
    ("change", "fragments"),
    [
        (lambda o: o.update(shovel="wk99"), ("unknown shovel 'wk99'", "prototype, wk55")),
        (lambda o: o.update(shovel="/etc/passwd"), ("unknown shovel '/etc/passwd'",)),
        (lambda o: o.update(material="granite"), ("unknown material 'granite'",)),
        (lambda o: o.pop("shovel"), ("has no 'shovel'",)),
        (lambda o: o["shovel"].pop("handle_mass"), ("handle_mass", "missing")),
        (lambda o: o["material"].update(density="heavy"), ("density", "kg/m³")),
        (lambda o: o.update(noise=10), ("hpinn.noise", "fraction")),
        (lambda o: o.update(dt=-0.1), ("hpinn.dt", "> 0")),
        (lambda o: o.update(seed=1.5), ("hpinn.seed", "integer")),
        (lambda o: o.update(format_version=9), ("format_version",)),
        (
            lambda o: o.update(split={"train": ["0", "1"], "test": ["9"]}),
            ("'9'", "not in the data"),
        ),
        (lambda o: o.update(split={"train": ["0", "1"], "test": ["1", "2"]}), ("both",)),
        (lambda o: o.update(split={"train": ["0"], "test": ["1"]}), ("'2' is in neither",)),
        (lambda o: o.update(dt=0.1), ("cycle '1' is sampled every", "metadata says dt")),
    ],
)
def test_invalid_metadata(
    tmp_path: Path,
    meta: DatasetMeta,
    change: Callable[[dict[str, object]], None],
    fragments: tuple[str, ...],
) -> None:
    _expect(_meta_case(tmp_path, meta, change), *fragments)


def test_unknown_metadata_keys_are_kept_and_reported(tmp_path: Path, meta: DatasetMeta) -> None:
    def add(o: dict[str, object]) -> None:
        o.update(nosie=0.1, vendor={"tool": "other", "rev": 3})

    data = load_dataset(_meta_case(tmp_path, meta, add))
    assert data.meta.foreign == {"nosie": 0.1, "vendor": {"tool": "other", "rev": 3}}
    assert data.meta.noise == meta.noise  # the misspelt key is not taken for the known one
    report = data.meta.foreign_report()
    assert report is not None
    assert "'nosie' (did you mean 'noise'?)" in report and "'vendor'" in report
    assert meta.foreign_report() is None
    out = write_dataset(data, tmp_path / "again.parquet")
    again = load_dataset(out)
    assert again.meta.foreign == data.meta.foreign
    assert again.fingerprint == data.fingerprint


def test_shovel_by_shipped_name_is_accepted(tmp_path: Path, meta: DatasetMeta) -> None:
    path = _meta_case(tmp_path, meta, lambda o: o.update(shovel="prototype", material="ore-1to7"))
    data = load_dataset(path)
    assert data.meta.shovel.name == "prototype"
    assert data.meta.material.name == "ore-1to7"


def test_invalid_json_and_missing_file(tmp_path: Path, meta: DatasetMeta) -> None:
    csv = tmp_path / "j.csv"
    write_dataset(make_columns(), csv, meta)
    csv.with_name(csv.name + ".meta.json").write_text("{not json")
    with pytest.raises(
        DatasetError, match=re.escape("j.csv.meta.json: metadata 'hpinn' is not valid JSON")
    ):
        load_dataset(csv)
    _expect(tmp_path / "nothere.parquet", "file not found")
    (tmp_path / "garbage.parquet").write_bytes(b"not parquet at all")
    _expect(tmp_path / "garbage.parquet", "not a readable Parquet file")


def test_in_memory_errors_name_the_source(meta: DatasetMeta) -> None:
    cols = make_columns()
    cols["r"] = cols["r"].copy()
    cols["r"][0] = np.nan
    with pytest.raises(DatasetError, match=r"^upload\.csv: column 'r', row 0: value is nan"):
        Dataset.from_frame(cols, replace(meta), source="upload.csv")
