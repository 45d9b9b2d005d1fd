"""The validation gate of dataset tables (conventions §4): one check for every source.

`validate_table` is the gate every table passes, whether it comes from a file
(`hpinn.data.load_dataset`), from the simulator or from a service upload (through
`hpinn.data.Dataset.from_frame`). It checks, in this order, and raises `DatasetError` naming
the source, the column, the row and the fix:

1. required columns present (``cycle_id, t, psi, r, depth``); motor forces both or neither;
2. column types: ``cycle_id`` integer or string, every other column numeric;
3. no empty (null) values, no NaN or ±Inf;
4. every cycle has at least 3 samples, strictly increasing ``t`` and a uniform interval
   (relative tolerance ``DT_RTOL`` = 1e-4 of the cycle's mean interval);
5. ``depth`` ≥ 0;
6. the metadata's ``dt`` (when given) matches every cycle; the recorded split (when given)
   names each cycle exactly once (`check_meta`, also run by `Dataset.with_meta`).

Rows are grouped by cycle in the order cycles first appear; within a cycle the file order is
kept (and must already be sorted by ``t``). Columns other than those of `hpinn.data.columns`
are ignored.

Rows are numbered from 0 in the order of the source table; for CSV files the message also
gives the file line (the header is line 1, so row ``i`` is line ``i + 2``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Final, NamedTuple

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from hpinn.data import columns as cols
from hpinn.data._errors import DatasetError
from hpinn.data.meta import DatasetMeta

__all__ = ["DT_RTOL", "MIN_SAMPLES", "ValidTable", "Where", "check_meta", "validate_table"]

#: Relative tolerance on the uniformity of ``t`` within a cycle (and on the metadata ``dt``).
DT_RTOL: Final = 1e-4
#: Fewest samples a cycle may have (central differences need three).
MIN_SAMPLES: Final = 3

FloatArray = NDArray[np.float64]


class ValidTable(NamedTuple):
    """A table that passed the gate, grouped by cycle.

    Attributes:
        cycle_ids: cycle ids in order of first appearance.
        offsets: ``(n_cycles + 1,)`` row offsets of each cycle in ``data``.
        dts: ``(n_cycles,)`` each cycle's sampling interval (s).
        data: the given numeric columns (float64, rows grouped by cycle, contiguous).
    """

    cycle_ids: tuple[str, ...]
    offsets: NDArray[np.int64]
    dts: FloatArray
    data: dict[str, FloatArray]


class Where:
    """Formats the location of a problem for error messages."""

    def __init__(self, source: str, *, csv_lines: bool) -> None:
        self.source = source
        self.csv_lines = csv_lines

    def row(self, index: int) -> str:
        index = int(index)
        return f"row {index} (line {index + 2})" if self.csv_lines else f"row {index}"

    def error(self, column: str | None, row: int | None, message: str) -> DatasetError:
        where = []
        if column is not None:
            where.append(f"column {column!r}")
        if row is not None:
            where.append(self.row(row))
        prefix = f"{self.source}: {', '.join(where)}" if where else self.source
        return DatasetError(f"{prefix}: {message}")


def validate_table(
    frame: pa.Table | Mapping[str, Any],
    meta: DatasetMeta,
    *,
    source: str = "<memory>",
    csv_lines: bool = False,
) -> ValidTable:
    """Check a long-form table against the rules of the module docstring; group it by cycle.

    Args:
        frame: a ``pyarrow.Table`` or a mapping of column name to a 1-D array or list.
        meta: the dataset's metadata (its ``dt`` and split are checked against the cycles).
        source: name used in error messages (a file path, or ``<memory>``).
        csv_lines: also give CSV file line numbers in error messages.

    Raises:
        DatasetError: the table breaks one of the rules, naming source, column, row and fix.
    """
    where = Where(source, csv_lines=csv_lines)
    table = _as_table(frame, where)
    present = set(table.column_names)
    missing = [c for c in (cols.CYCLE_ID, *cols.REQUIRED_FLOAT_COLUMNS) if c not in present]
    if missing:
        raise where.error(
            None,
            None,
            f"missing required column(s) {', '.join(map(repr, missing))}; a dataset needs "
            f"{cols.CYCLE_ID}, {', '.join(cols.REQUIRED_FLOAT_COLUMNS)} "
            "(see hpinn.data.columns)",
        )
    for group in (cols.FORCE_COLUMNS, cols.CLEAN_FORCE_COLUMNS):
        have = [c for c in group if c in present]
        if have and len(have) != len(group):
            lacking = [c for c in group if c not in present]
            raise where.error(
                None,
                None,
                f"column {have[0]!r} is present but {lacking[0]!r} is missing; give both "
                f"{' and '.join(group)} or neither",
            )
    raw_ids = _id_column(table, where)
    given = [c for c in cols.FLOAT_COLUMNS if c in present]
    values = {c: _float_column(table, c, where) for c in given}

    # Group rows by cycle (cycles in order of first appearance, rows in file order).
    uniques, first, inverse = np.unique(raw_ids, return_index=True, return_inverse=True)
    rank = np.empty(len(uniques), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(uniques))
    codes = rank[inverse.reshape(-1)]
    perm = np.argsort(codes, kind="stable")
    ids_in_order = tuple(str(u) for u in uniques[np.argsort(first, kind="stable")])
    counts = np.bincount(codes, minlength=len(uniques))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    codes_sorted = codes[perm]

    short = np.flatnonzero(counts < MIN_SAMPLES)
    if short.size:
        c = int(short[0])
        raise where.error(
            cols.CYCLE_ID,
            int(perm[offsets[c]]),
            f"cycle {ids_in_order[c]!r} has {int(counts[c])} sample(s); every cycle needs "
            f"at least {MIN_SAMPLES} (drop it or merge it with its neighbours)",
        )

    t = values[cols.TIME][perm]
    dts = _check_time(t, perm, codes_sorted, offsets, ids_in_order, where)

    depth = values["depth"]
    negative = np.flatnonzero(depth < 0.0)
    if negative.size:
        i = int(negative[0])
        raise where.error(
            "depth",
            i,
            f"depth is {float(depth[i])!r} m; depth is the vertical distance of the teeth "
            "below the pile surface and must be >= 0 (use 0 outside the pile)",
        )
    check_meta(meta, dts, ids_in_order, offsets, perm, where)
    data = {c: np.ascontiguousarray(v[perm]) for c, v in values.items()}
    return ValidTable(cycle_ids=ids_in_order, offsets=offsets, dts=dts, data=data)


def _as_table(frame: pa.Table | Mapping[str, Any], where: Where) -> pa.Table:
    if isinstance(frame, pa.Table):
        return frame
    if isinstance(frame, Mapping):
        lengths = {k: len(v) for k, v in frame.items()}
        if len(set(lengths.values())) > 1:
            raise where.error(
                None,
                None,
                f"columns have different lengths {lengths}; every column needs one value per row",
            )
        try:
            return pa.table(
                {k: (np.asarray(v) if not isinstance(v, list) else v) for k, v in frame.items()}
            )
        except (pa.ArrowException, TypeError, ValueError) as exc:
            raise where.error(None, None, f"cannot build a table from the columns: {exc}") from exc
    raise DatasetError(
        f"{where.source}: expected a pyarrow.Table or a mapping of columns, got "
        f"{type(frame).__name__}"
    )


def _first_null(column: pa.ChunkedArray) -> int | None:
    if column.null_count == 0:
        return None
    mask = column.is_null().to_numpy(zero_copy_only=False)
    return int(np.flatnonzero(mask)[0])


def _id_column(table: pa.Table, where: Where) -> NDArray[np.str_]:
    column = table.column(cols.CYCLE_ID)
    null = _first_null(column)
    if null is not None:
        raise where.error(cols.CYCLE_ID, null, "cycle id is empty; every row needs a cycle id")
    kind = column.type
    if pa.types.is_integer(kind):
        values = column.to_numpy().astype(np.int64).astype(str)
    elif pa.types.is_string(kind) or pa.types.is_large_string(kind):
        values = np.array(column.to_pylist(), dtype=str)
        empty = np.flatnonzero(np.char.str_len(values) == 0) if values.size else np.zeros(0)
        if empty.size:
            raise where.error(
                cols.CYCLE_ID, int(empty[0]), "cycle id is empty; every row needs a cycle id"
            )
    else:
        raise where.error(
            cols.CYCLE_ID,
            None,
            f"has type {kind}; cycle ids must be integers or strings (not floats or booleans)",
        )
    return values


def _float_column(table: pa.Table, name: str, where: Where) -> FloatArray:
    column = table.column(name)
    unit = cols.UNITS[name]
    null = _first_null(column)
    if null is not None:
        raise where.error(name, null, f"value is empty (null); give a number in {unit}")
    kind = column.type
    if pa.types.is_floating(kind) or pa.types.is_integer(kind):
        values = np.asarray(column.to_numpy(), dtype=np.float64)
    elif pa.types.is_string(kind) or pa.types.is_large_string(kind):
        for i, text in enumerate(column.to_pylist()):
            try:
                float(text)
            except (TypeError, ValueError):
                raise where.error(
                    name, i, f"holds {text!r}, which is not a number; give a number in {unit}"
                ) from None
        raise where.error(name, None, f"is stored as text ({kind}); store numbers in {unit}")
    else:
        raise where.error(name, None, f"has type {kind}; it must be numeric (float, in {unit})")
    bad = np.flatnonzero(~np.isfinite(values))
    if bad.size:
        i = int(bad[0])
        raise where.error(name, i, f"value is {float(values[i])!r}; every value must be finite")
    return values


def _check_time(
    t: FloatArray,
    perm: NDArray[np.int64],
    codes_sorted: NDArray[np.int64],
    offsets: NDArray[np.int64],
    ids: tuple[str, ...],
    where: Where,
) -> FloatArray:
    """Check strictly increasing, uniform ``t`` per cycle; return each cycle's interval."""
    step = np.diff(t)
    same = codes_sorted[1:] == codes_sorted[:-1]
    backwards = np.flatnonzero(same & (step <= 0.0))
    if backwards.size:
        k = int(backwards[0])
        raise where.error(
            cols.TIME,
            int(perm[k + 1]),
            f"t = {float(t[k + 1])!r} s does not increase (previous sample of cycle "
            f"{ids[codes_sorted[k]]!r}, {where.row(int(perm[k]))}, has t = {float(t[k])!r} s); "
            "sort the rows of each cycle by t and drop duplicate time stamps",
        )
    first, last = offsets[:-1], offsets[1:] - 1
    dts = (t[last] - t[first]) / (last - first)
    expected = dts[codes_sorted[1:]]
    uneven = np.flatnonzero(same & (np.abs(step - expected) > DT_RTOL * expected))
    if uneven.size:
        k = int(uneven[0])
        c = int(codes_sorted[k])
        raise where.error(
            cols.TIME,
            int(perm[k + 1]),
            f"t steps by {float(step[k]):.6g} s from the previous sample, but cycle "
            f"{ids[c]!r} averages {float(dts[c]):.6g} s per step; samples must be uniform in t "
            "within a cycle (resample the cycle to a uniform grid)",
        )
    return np.asarray(dts, dtype=np.float64)


def check_meta(
    meta: DatasetMeta,
    dts: FloatArray,
    ids: tuple[str, ...],
    offsets: NDArray[np.int64],
    perm: NDArray[np.int64],
    where: Where,
) -> None:
    """Check the metadata's ``dt`` and recorded split against the cycles (rule 6).

    Args:
        meta: the metadata.
        dts, ids, offsets: each cycle's interval, id and row offsets (grouped order).
        perm: the source row of each grouped row (for the row numbers of messages).
        where: the source, for messages.
    """
    if meta.dt is not None:
        off = np.flatnonzero(np.abs(dts - meta.dt) > DT_RTOL * meta.dt)
        if off.size:
            c = int(off[0])
            raise where.error(
                cols.TIME,
                int(perm[offsets[c]]),
                f"cycle {ids[c]!r} is sampled every {float(dts[c])!r} s but the metadata says dt = "
                f"{meta.dt!r} s; fix the metadata 'dt' (use null when cycles differ)",
            )
    if meta.split is None:
        return
    known = set(ids)
    train, test = meta.split.train, meta.split.test
    for name, part in (("train", train), ("test", test)):
        unknown = [c for c in part if c not in known]
        if unknown:
            raise where.error(
                None,
                None,
                f"metadata split '{name}' names cycle {unknown[0]!r}, which is not "
                "in the data; the split must list the data's own cycle ids",
            )
        if len(set(part)) != len(part):
            raise where.error(None, None, f"metadata split '{name}' lists a cycle twice")
    both = set(train) & set(test)
    if both:
        raise where.error(
            None, None, f"cycle {sorted(both)[0]!r} is in both the train and the test split"
        )
    left = [c for c in ids if c not in set(train) and c not in set(test)]
    if left:
        raise where.error(
            None,
            None,
            f"cycle {left[0]!r} is in neither the train nor the test split; the "
            "split must name every cycle once (or be null)",
        )
