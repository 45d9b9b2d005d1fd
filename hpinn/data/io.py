"""Reading and writing dataset files: Parquet, or CSV with a JSON sidecar (conventions §4).

* ``*.parquet`` / ``*.pq``: the long-form table; the metadata JSON (`hpinn.data.meta`) is the
  schema's key-value metadata entry ``hpinn``. Written with zstd compression.
* ``*.csv``: the long-form table with a header row; the metadata JSON is the sidecar file
  ``<file>.meta.json`` next to it (``data.csv`` -> ``data.csv.meta.json``). Floats are written
  in their shortest round-trip form, so a CSV round trip is exact.

Writing is deterministic (same content -> same bytes) and atomic (a temporary file in the same
folder is renamed over the target), so a reader never sees half a file.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Final

import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from hpinn.data import columns as cols
from hpinn.data._errors import DatasetError
from hpinn.data.dataset import Dataset
from hpinn.data.meta import META_KEY, DatasetMeta

__all__ = ["PARQUET_SUFFIXES", "load_dataset", "sidecar_path", "write_dataset"]

PARQUET_SUFFIXES: Final = (".parquet", ".pq")
CSV_SUFFIXES: Final = (".csv",)


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """The metadata sidecar of a CSV dataset: ``<file>.meta.json``."""
    p = Path(path)
    return p.with_name(p.name + ".meta.json")


def _format(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in PARQUET_SUFFIXES:
        return "parquet"
    if suffix in CSV_SUFFIXES:
        return "csv"
    raise DatasetError(
        f"{path}: unsupported file type {path.suffix!r}; use .parquet (or .pq) or .csv"
    )


def load_dataset(path: str | os.PathLike[str], *, smooth_window: int | None = None) -> Dataset:
    """Read and validate a dataset file.

    Args:
        path: a ``.parquet``/``.pq`` file with ``hpinn`` metadata, or a ``.csv`` file with its
            ``<file>.meta.json`` sidecar.
        smooth_window: smoothing window of the differentiator for derivative columns that are
            absent and have to be computed (None: none).

    Raises:
        DatasetError: the file is missing, unreadable or invalid; the message names the file,
            and where they apply the column and the row, and the fix.
    """
    p = Path(path)
    kind = _format(p)
    if not p.is_file():
        raise DatasetError(f"{p}: file not found (give the path of a .parquet or .csv dataset)")
    if kind == "parquet":
        try:
            table = pq.read_table(p)
        except (pa.ArrowException, OSError) as exc:
            raise DatasetError(f"{p}: not a readable Parquet file ({exc})") from exc
        raw = (table.schema.metadata or {}).get(META_KEY.encode())
        if raw is None:
            raise DatasetError(
                f"{p}: no '{META_KEY}' entry in the Parquet key-value metadata; write the file "
                "with hpinn.data.write_dataset (or `hpinn simulate`), or add the JSON object of "
                "conventions §4 under that key"
            )
        meta = DatasetMeta.from_json(raw, source=str(p))
        return Dataset.from_frame(table, meta, source=str(p), smooth_window=smooth_window)
    side = sidecar_path(p)
    if not side.is_file():
        raise DatasetError(
            f"{p}: metadata sidecar {side.name} not found next to the CSV file; write the file "
            "with hpinn.data.write_dataset, or create the sidecar with the JSON object of "
            "conventions §4 (shovel, material, ...)"
        )
    meta = DatasetMeta.from_json(side.read_bytes(), source=str(side))
    try:
        table = pa_csv.read_csv(
            p,
            convert_options=pa_csv.ConvertOptions(
                column_types={cols.CYCLE_ID: pa.string()}, strings_can_be_null=False
            ),
        )
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(f"{p}: not a readable CSV file ({exc})") from exc
    return Dataset.from_frame(
        table, meta, source=str(p), smooth_window=smooth_window, csv_lines=True
    )


def write_dataset(
    data: Dataset | pa.Table | Mapping[str, Any],
    path: str | os.PathLike[str],
    meta: DatasetMeta | None = None,
    *,
    include_computed: bool = False,
) -> Path:
    """Validate and write a dataset as Parquet or CSV (chosen by the file extension).

    Args:
        data: a `Dataset`, or a long-form table (``pyarrow.Table`` or mapping of columns).
        path: target file, ``.parquet``/``.pq`` or ``.csv`` (the CSV's sidecar is written
            next to it). Missing parent folders are created.
        meta: the metadata; required for a table, and replaces a dataset's own when given.
        include_computed: also write derivative columns the loader computed.

    Returns:
        The path written.

    Raises:
        DatasetError: invalid data or metadata, or an unsupported extension.
    """
    p = Path(path)
    kind = _format(p)
    if isinstance(data, Dataset):
        dataset = data if meta is None else data.with_meta(meta)
    else:
        if meta is None:
            raise DatasetError(f"{p}: write_dataset needs `meta` when given a table")
        dataset = Dataset.from_frame(data, meta, source=str(p))
    table = dataset.to_table(include_computed=include_computed)
    meta_json = dataset.meta.to_json()
    p.parent.mkdir(parents=True, exist_ok=True)
    if kind == "parquet":
        table = table.replace_schema_metadata({META_KEY: meta_json})
        _atomic(p, lambda tmp: pq.write_table(table, tmp, compression="zstd"))
    else:
        pretty = json.dumps(json.loads(meta_json), indent=2, sort_keys=True) + "\n"
        _atomic(sidecar_path(p), lambda tmp: Path(tmp).write_text(pretty, encoding="utf-8"))
        _atomic(p, lambda tmp: pa_csv.write_csv(table, tmp))
    return p


def _atomic(target: Path, write: Any) -> None:
    """Write through a temporary sibling file, then rename it over ``target``."""
    tmp = target.with_name(f".{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(str(tmp))
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
