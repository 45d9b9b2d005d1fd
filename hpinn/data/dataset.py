"""The validated, in-memory dataset: long-form dig cycles plus their metadata (conventions §4).

`Dataset.from_frame` passes every table through the one gate, `hpinn.data.validate`
(whether it comes from a file, from the simulator or from a service upload), then fills in
the derivative columns that are absent with `hpinn.data.batching.complete_derivatives`
(central differences, one-sided ends, cycle by cycle with its own interval;
`Dataset.computed_columns` lists them). `Dataset.to_batch` pads cycles into a masked
`SequenceBatch` with `hpinn.data.batching.padded_batch`; `Dataset.train_test` splits with
`hpinn.data.split.make_split`.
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
from hpinn.data.batching import complete_derivatives, padded_batch
from hpinn.data.meta import DatasetMeta, Split
from hpinn.data.split import make_split
from hpinn.data.validate import Where, check_meta, validate_table
from hpinn.types import SequenceBatch

__all__ = ["Cycle", "Dataset", "TrainTest"]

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
            DatasetError: the table breaks one of the rules of `hpinn.data.validate`.
        """
        valid = validate_table(frame, meta, source=source, csv_lines=csv_lines)
        computed = _complete_columns(valid.data, valid.offsets, valid.dts, smooth_window)
        return cls(
            meta=meta,
            cycle_ids=valid.cycle_ids,
            offsets=valid.offsets,
            dts=valid.dts,
            data=valid.data,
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
        where = Where(self.source, csv_lines=False)
        check_meta(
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
        return padded_batch(
            self._data,
            self._offsets[positions],
            lengths,
            self._dts[positions],
            dtype=dtype,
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


def _complete_columns(
    data: dict[str, FloatArray],
    offsets: NDArray[np.int64],
    dts: FloatArray,
    smooth_window: int | None,
) -> list[str]:
    """Fill in ``data``'s absent derivative columns, cycle by cycle; return their names."""
    missing = [c for c in cols.DERIVATIVE_COLUMNS if c not in data]
    if not missing:
        return []
    bounds = list(zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True))
    views = [{c: data[c][a:b] for c in ("psi", "r")} for a, b in bounds]
    done = complete_derivatives(views, dts.tolist(), smooth_window=smooth_window)
    for name in missing:
        parts = [d[name] for d in done]
        data[name] = np.concatenate(parts) if parts else np.zeros(0, dtype=np.float64)
    return missing
