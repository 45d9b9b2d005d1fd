"""The validated, in-memory dataset: long-form dig cycles plus their metadata (conventions §4).

`Dataset.from_frame` is the one gate every table passes, whether it comes from a file
(`hpinn.data.load_dataset`), from the simulator or from a service upload. It checks, in this
order, and raises `DatasetError` naming the source, the column, the row and the fix:

1. required columns present (``cycle_id, t, psi, r, depth``); motor forces both or neither;
2. column types: ``cycle_id`` integer or string, every other column numeric;
3. no empty (null) values, no NaN or ±Inf;
4. every cycle has at least 3 samples, strictly increasing ``t`` and a uniform interval
   (relative tolerance ``DT_RTOL`` = 1e-4 of the cycle's mean interval);
5. ``depth`` ≥ 0;
6. the metadata's ``dt`` (when given) matches every cycle; the recorded split (when given)
   names each cycle exactly once.

Rows are grouped by cycle in the order cycles first appear; within a cycle the file order is
kept (and must already be sorted by ``t``). Columns other than those of `hpinn.data.columns`
are ignored. Derivative columns that are absent are computed from the positions with
`hpinn.physics.differentiate.differentiate` (central differences, one-sided ends), cycle by
cycle with its own interval; `Dataset.computed_columns` lists them.

Rows are numbered from 0 in the order of the source table; for CSV files the message also
gives the file line (the header is line 1, so row ``i`` is line ``i + 2``).
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import Any, Final, NamedTuple

import numpy as np
import pyarrow as pa
import torch
from numpy.typing import NDArray

from hpinn.data import columns as cols
from hpinn.data._errors import DatasetError
from hpinn.data.meta import DatasetMeta, Split
from hpinn.physics.differentiate import differentiate
from hpinn.types import SequenceBatch

__all__ = ["DT_RTOL", "Cycle", "Dataset", "TrainTest", "make_split"]

#: Relative tolerance on the uniformity of ``t`` within a cycle (and on the metadata ``dt``).
DT_RTOL: Final = 1e-4
#: Fewest samples a cycle may have (central differences need three).
MIN_SAMPLES: Final = 3

FloatArray = NDArray[np.float64]
_CANONICAL_INT: Final = re.compile(r"^(0|-?[1-9][0-9]*)$")


@dataclass(frozen=True)
class Cycle:
    """One dig cycle: its samples in time order.

    Attributes:
        cycle_id: the cycle's identifier.
        dt: its sampling interval (s).
        values: read-only ``(n,)`` float64 arrays keyed by column name (``t`` included).
    """

    cycle_id: str
    dt: float
    values: Mapping[str, FloatArray]

    @property
    def n_samples(self) -> int:
        return int(self.values[cols.TIME].shape[0])

    def __getitem__(self, column: str) -> FloatArray:
        try:
            return self.values[column]
        except KeyError:
            raise KeyError(
                f"cycle {self.cycle_id!r} has no column {column!r}; it has {', '.join(self.values)}"
            ) from None


class TrainTest(NamedTuple):
    """A dataset divided into its training and test cycles."""

    train: Dataset
    test: Dataset


class _Where:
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


class Dataset:
    """A validated dataset of dig cycles with its metadata.

    Build one with `Dataset.from_frame` or `hpinn.data.load_dataset`; the constructor is
    private. Instances are immutable: arrays handed out are read-only.

    Attributes:
        meta: the dataset's `DatasetMeta`.
        source: where the data came from (file path or ``<memory>``), for messages.
        computed_columns: derivative columns that were absent and have been computed.
        fingerprint: sha256 (hex) of the canonical content: metadata JSON, cycle ids and
            lengths, and every column that was given (computed columns are derived from them).
    """

    def __init__(
        self,
        *,
        meta: DatasetMeta,
        cycle_ids: tuple[str, ...],
        offsets: NDArray[np.int64],
        dts: FloatArray,
        data: dict[str, FloatArray],
        computed_columns: frozenset[str],
        source: str,
    ) -> None:
        for array in data.values():
            array.setflags(write=False)
        self.meta = meta
        self.source = source
        self.computed_columns = computed_columns
        self._cycle_ids = cycle_ids
        self._index = {cid: i for i, cid in enumerate(cycle_ids)}
        self._offsets = offsets
        self._dts = dts
        self._data = data
        self.fingerprint = self._fingerprint()

    # -- construction ---------------------------------------------------------------------

    @classmethod
    def from_frame(
        cls,
        frame: pa.Table | Mapping[str, Any],
        meta: DatasetMeta,
        *,
        source: str = "<memory>",
        smooth_window: int | None = None,
        csv_lines: bool = False,
    ) -> Dataset:
        """Validate a long-form table and build a dataset from it.

        Args:
            frame: a ``pyarrow.Table`` or a mapping of column name to a 1-D array or list.
            meta: the dataset's metadata.
            source: name used in error messages (a file path, or ``<memory>``).
            smooth_window: passed to the differentiator for derivative columns that have to
                be computed (None: no smoothing). Ignored when every derivative is given.
            csv_lines: also give CSV file line numbers in error messages.

        Raises:
            DatasetError: the table breaks one of the rules of the module docstring.
        """
        where = _Where(source, csv_lines=csv_lines)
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
        _check_meta(meta, dts, ids_in_order, offsets, perm, where)

        data = {c: np.ascontiguousarray(v[perm]) for c, v in values.items()}
        computed = _compute_derivatives(data, offsets, dts, smooth_window)
        return cls(
            meta=meta,
            cycle_ids=ids_in_order,
            offsets=offsets,
            dts=dts,
            data=data,
            computed_columns=frozenset(computed),
            source=source,
        )

    # -- accessors ------------------------------------------------------------------------

    @property
    def cycle_ids(self) -> tuple[str, ...]:
        """Cycle ids in dataset order."""
        return self._cycle_ids

    @property
    def n_cycles(self) -> int:
        return len(self._cycle_ids)

    @property
    def n_samples(self) -> int:
        return int(self._offsets[-1])

    @property
    def columns(self) -> tuple[str, ...]:
        """Numeric columns present (given or computed), in canonical order."""
        return tuple(c for c in cols.FLOAT_COLUMNS if c in self._data)

    @property
    def has_forces(self) -> bool:
        """Whether the measured motor forces are present."""
        return all(c in self._data for c in cols.FORCE_COLUMNS)

    @property
    def is_synthetic(self) -> bool:
        """Whether the latent truths (F_t, F_n, m_t) are present."""
        return all(c in self._data for c in cols.LATENT_COLUMNS)

    @property
    def split(self) -> Split | None:
        return self.meta.split

    def column(self, name: str) -> FloatArray:
        """All samples of one column (read-only), cycles in dataset order."""
        if name not in self._data:
            raise KeyError(f"dataset has no column {name!r}; it has {', '.join(self.columns)}")
        return self._data[name]

    def cycle_lengths(self) -> NDArray[np.int64]:
        """Number of samples of each cycle, in dataset order."""
        return np.diff(self._offsets)

    def cycle_dts(self) -> FloatArray:
        """Sampling interval of each cycle (s), in dataset order."""
        return self._dts.copy()

    def cycle(self, cycle_id: str | int) -> Cycle:
        """One cycle by id."""
        i = self._position(cycle_id)
        a, b = int(self._offsets[i]), int(self._offsets[i + 1])
        view = {c: v[a:b] for c, v in self._data.items()}
        return Cycle(self._cycle_ids[i], float(self._dts[i]), MappingProxyType(view))

    def cycles(self) -> Iterator[Cycle]:
        """Iterate over the cycles in dataset order."""
        for cid in self._cycle_ids:
            yield self.cycle(cid)

    def _position(self, cycle_id: str | int) -> int:
        try:
            return self._index[str(cycle_id)]
        except KeyError:
            raise KeyError(
                f"{self.source}: no cycle {str(cycle_id)!r}; the dataset has {self.n_cycles} "
                "cycles (see Dataset.cycle_ids)"
            ) from None

    # -- derived datasets -----------------------------------------------------------------

    def subset(self, cycle_ids: Sequence[str | int]) -> Dataset:
        """The dataset restricted to ``cycle_ids`` (in the given order).

        The recorded split, if any, is restricted to the same cycles.
        """
        positions = [self._position(c) for c in cycle_ids]
        if len(set(positions)) != len(positions):
            raise ValueError("Dataset.subset: cycle_ids contains duplicates")
        ids = tuple(self._cycle_ids[p] for p in positions)
        lengths = self.cycle_lengths()[positions]
        rows = np.concatenate(
            [np.arange(self._offsets[p], self._offsets[p + 1]) for p in positions]
            or [np.zeros(0, dtype=np.int64)]
        )
        keep = set(ids)
        meta = self.meta
        if meta.split is not None:
            meta = replace(
                meta,
                split=Split(
                    train=tuple(c for c in ids if c in keep and c in set(meta.split.train)),
                    test=tuple(c for c in ids if c in keep and c in set(meta.split.test)),
                ),
            )
        return Dataset(
            meta=meta,
            cycle_ids=ids,
            offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            dts=self._dts[positions],
            data={c: np.ascontiguousarray(v[rows]) for c, v in self._data.items()},
            computed_columns=self.computed_columns,
            source=self.source,
        )

    def train_test(self, *, test_fraction: float = 0.2, seed: int = 0) -> TrainTest:
        """Split into training and test cycles.

        The split recorded in the metadata is honoured when there is one; ``test_fraction``
        and ``seed`` are used only to draw a split for data that has none (`make_split`).
        """
        split = self.meta.split or make_split(self._cycle_ids, test_fraction, seed)
        return TrainTest(train=self.subset(split.train), test=self.subset(split.test))

    def with_meta(self, meta: DatasetMeta) -> Dataset:
        """The same data with other metadata (validated against the cycles)."""
        where = _Where(self.source, csv_lines=False)
        _check_meta(
            meta, self._dts, self._cycle_ids, self._offsets, np.arange(self.n_samples), where
        )
        return Dataset(
            meta=meta,
            cycle_ids=self._cycle_ids,
            offsets=self._offsets,
            dts=self._dts,
            data=self._data,
            computed_columns=self.computed_columns,
            source=self.source,
        )

    # -- export ---------------------------------------------------------------------------

    def to_table(self, *, include_computed: bool = False) -> pa.Table:
        """The canonical long-form table (what `write_dataset` writes).

        ``cycle_id`` is written as int64 when every id is a canonical integer, else as text.
        Computed derivative columns are left out unless ``include_computed``.
        """
        lengths = self.cycle_lengths()
        ids = np.repeat(np.arange(self.n_cycles), lengths)
        if all(_CANONICAL_INT.match(c) for c in self._cycle_ids):
            id_values = np.array([int(c) for c in self._cycle_ids], dtype=np.int64)
            id_array: pa.Array = pa.array(id_values[ids], type=pa.int64())
        else:
            id_array = pa.array(np.array(self._cycle_ids, dtype=object)[ids], type=pa.string())
        arrays = {cols.CYCLE_ID: id_array}
        for c in self.columns:
            if c in self.computed_columns and not include_computed:
                continue
            arrays[c] = pa.array(self._data[c], type=pa.float64())
        return pa.table(arrays)

    def to_batch(
        self, cycle_ids: Sequence[str | int] | None = None, dtype: torch.dtype = torch.float32
    ) -> SequenceBatch:
        """Pad the cycles to a common length and stack them into a `SequenceBatch`.

        Padding repeats each cycle's last sample (so physics evaluated on padding stays
        finite); ``mask`` is False there. Motor forces, latent truths and clean forces are
        included when their columns are present.

        Args:
            cycle_ids: cycles to include, in this order (default: all, in dataset order).
            dtype: floating dtype of the tensors.
        """
        if not dtype.is_floating_point:
            raise ValueError(f"Dataset.to_batch: dtype must be a floating dtype, got {dtype}")
        ids = self._cycle_ids if cycle_ids is None else tuple(str(c) for c in cycle_ids)
        positions = np.array([self._position(c) for c in ids], dtype=np.int64)
        lengths = self.cycle_lengths()[positions] if len(ids) else np.zeros(0, dtype=np.int64)
        b = len(ids)
        steps = int(lengths.max()) if b else 0
        # (B, T) index of the source sample: last sample repeated on the padding.
        step = np.arange(steps)[None, :]
        starts = self._offsets[positions][:, None]
        index = starts + np.minimum(step, lengths[:, None] - 1)

        def channel(name: str) -> torch.Tensor:
            return torch.from_numpy(self._data[name][index]).to(dtype)

        def pair(a: str, c: str) -> torch.Tensor:
            return torch.stack([channel(a), channel(c)], dim=-1)  # (B, T, 2)

        def optional(name: str) -> torch.Tensor | None:
            return channel(name) if name in self._data else None

        return SequenceBatch(
            q=pair("psi", "r"),
            qd=pair("psi_dot", "r_dot"),
            qdd=pair("psi_ddot", "r_ddot"),
            depth=channel("depth"),
            dt=torch.from_numpy(self._dts[positions]).to(dtype),
            mask=torch.from_numpy(step < lengths[:, None]),
            motor_forces=pair(*cols.FORCE_COLUMNS) if self.has_forces else None,
            tangential_resistance=optional("tangential_resistance"),
            normal_resistance=optional("normal_resistance"),
            loaded_mass=optional("loaded_mass"),
            clean_motor_forces=(
                pair(*cols.CLEAN_FORCE_COLUMNS)
                if all(c in self._data for c in cols.CLEAN_FORCE_COLUMNS)
                else None
            ),
            cycle_ids=ids,
        )

    def __repr__(self) -> str:
        return (
            f"Dataset(source={self.source!r}, cycles={self.n_cycles}, samples={self.n_samples}, "
            f"shovel={self.meta.shovel.name!r}, fingerprint={self.fingerprint[:12]})"
        )

    def _fingerprint(self) -> str:
        h = hashlib.sha256()
        h.update(b"hpinn-dataset-v1\0")
        h.update(self.meta.to_json().encode())
        h.update(b"\0")
        h.update("\0".join(self._cycle_ids).encode())
        h.update(b"\0")
        h.update(self._offsets.astype("<i8").tobytes())
        for c in self.columns:
            if c in self.computed_columns:
                continue
            h.update(c.encode() + b"\0")
            h.update(self._data[c].astype("<f8").tobytes())
        return h.hexdigest()


def make_split(cycle_ids: Sequence[str], test_fraction: float, seed: int) -> Split:
    """A random train/test split of ``cycle_ids``, reproducible from ``seed``.

    ``round(n · test_fraction)`` cycles (at least one of each part when n ≥ 2) go to the test
    set, drawn with numpy's PCG64 generator; both parts keep the order of ``cycle_ids``.
    """
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    n = len(cycle_ids)
    n_test = round(n * test_fraction)
    if n >= 2:
        n_test = min(max(n_test, 1), n - 1)
    chosen = np.random.Generator(np.random.PCG64(seed)).permutation(n)[:n_test]
    is_test = np.zeros(n, dtype=bool)
    is_test[chosen] = True
    ids = [str(c) for c in cycle_ids]
    return Split(
        train=tuple(c for c, t in zip(ids, is_test, strict=True) if not t),
        test=tuple(c for c, t in zip(ids, is_test, strict=True) if t),
    )


# -- validation helpers ---------------------------------------------------------------------


def _as_table(frame: pa.Table | Mapping[str, Any], where: _Where) -> pa.Table:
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


def _id_column(table: pa.Table, where: _Where) -> NDArray[np.str_]:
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


def _float_column(table: pa.Table, name: str, where: _Where) -> FloatArray:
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
    where: _Where,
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


def _check_meta(
    meta: DatasetMeta,
    dts: FloatArray,
    ids: tuple[str, ...],
    offsets: NDArray[np.int64],
    perm: NDArray[np.int64],
    where: _Where,
) -> None:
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


def _compute_derivatives(
    data: dict[str, FloatArray],
    offsets: NDArray[np.int64],
    dts: FloatArray,
    smooth_window: int | None,
) -> list[str]:
    """Fill in absent derivative columns with the central-difference differentiator.

    Cycles with the same length and interval are differentiated together as one batch.
    """
    missing = [c for c in cols.DERIVATIVE_COLUMNS if c not in data]
    if not missing:
        return []
    lengths = np.diff(offsets)
    groups: dict[tuple[int, float], list[int]] = {}
    for i, (n, dt) in enumerate(zip(lengths.tolist(), dts.tolist(), strict=True)):
        groups.setdefault((int(n), float(dt)), []).append(i)
    total = int(offsets[-1])
    for name in missing:
        source, order = cols.DERIVATIVE_SOURCES[name]
        out = np.empty(total, dtype=np.float64)
        for (n, dt), members in groups.items():
            rows = offsets[members][:, None] + np.arange(n)[None, :]  # (B, n)
            x = torch.from_numpy(data[source][rows])
            d = differentiate(x, dt, dim=-1, order=order, smooth_window=smooth_window)
            out[rows] = d.detach().numpy()
        data[name] = out
    return missing
