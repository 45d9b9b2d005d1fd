"""The Arrow IPC form of ``POST /v1/predictions:batch`` (``application/vnd.apache.arrow.stream``).

Request: one Arrow IPC stream holding one long-form table, one row per sample (any number of
record batches), with the columns

* ``window`` (integer, required): the window of the row, ``0, 0, …, 1, 1, …``: windows in
  request order, each window's rows contiguous, numbered from 0 without gaps;
* the sample arrays of :class:`~app.predictions.schemas.WindowIn` (numbers; float64 is read
  as is, other numeric types are converted): ``psi``, ``r``, ``depth`` required,
  ``psi_dot``, ``r_dot``, ``psi_ddot``, ``r_ddot``, ``t``, ``hoist_force``, ``crowd_force``
  optional — a window whose rows are all null in an optional column does not give it;
* the per-window values ``dt``, ``shovel_id``, ``cycle_id``, ``start_index`` (optional;
  the same on every row of a window, null for "not given");

and, in the schema's metadata under the key ``hpinn``, an optional JSON object with the
request's ``model``, ``material``, ``shovel`` and ``intervals`` (as in the JSON body).

The windows become the same :class:`WindowIn` objects the JSON body gives and go through the
same checks (:mod:`app.predictions.validation`), the same forward pass and the same stored run;
what JSON's parser checks per element (numbers, finite, known fields) is checked here per
column with numpy, and errors name the same fields (``windows[3].psi[17]``).

Response (``Accept: application/vnd.apache.arrow.stream``): an Arrow IPC stream of one table,
one row per sample: ``window`` (int32) and the output arrays of
:class:`~app.predictions.schemas.WindowResult` (``hoist_force``, ``crowd_force``, and each of
``tangential_resistance``, ``normal_resistance``, ``kinetic_energy``, ``potential_energy``,
``loaded_mass`` that the model estimates), and with ``intervals`` the calibrated 90 %
intervals of F_t, F_n and m_t as ``<latent>_lower`` and ``<latent>_upper`` columns
(:data:`INTERVAL_LATENTS`); the rest of the JSON response (id, model, latencies, warnings,
each window's index, steps, dt, tags, residuals, drive limits and each interval's ``level``)
is the schema's ``hpinn`` metadata, a JSON object.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import orjson
import pyarrow as pa
import pyarrow.compute as pc
from pydantic import BaseModel, TypeAdapter, ValidationError

from app.core.errors import FieldError, InvalidInput
from app.predictions import render
from app.predictions.schemas import (
    _STRICT,
    BatchPredictionOut,
    IntervalsField,
    LatentInterval,
    MaterialOverrides,
    ModelSelector,
    ShovelField,
    WindowIn,
    WindowResult,
)
from hpinn.names import OUTPUT_NAMES

__all__ = ["ARROW_MEDIA_TYPE", "ArrowBatch", "read_batch", "wants_arrow", "write_batch"]

ARROW_MEDIA_TYPE = "application/vnd.apache.arrow.stream"
METADATA_KEY = b"hpinn"

FloatArray = npt.NDArray[np.float64]
_REQUIRED = ("psi", "r", "depth")
_OPTIONAL = ("psi_dot", "r_dot", "psi_ddot", "r_ddot", "t", "hoist_force", "crowd_force")
_SCALARS = ("dt", "shovel_id", "cycle_id", "start_index")
_COLUMNS = ("window", *_REQUIRED, *_OPTIONAL, *_SCALARS)
_WINDOW_FIELDS = tuple(WindowIn.model_fields)
OUTPUT_ARRAYS: tuple[str, ...] = OUTPUT_NAMES
"""The per-sample outputs of a response, one column each (the library's one list)."""
INTERVAL_LATENTS = ("tangential_resistance", "normal_resistance", "loaded_mass")
"""The latents whose calibrated intervals a response carries when asked (``intervals``):
columns ``<latent>_lower`` and ``<latent>_upper``, the level in the metadata."""


class BatchOptions(BaseModel):
    """The ``hpinn`` metadata of an Arrow request: what a JSON batch body holds besides its
    windows."""

    model_config = _STRICT

    model: ModelSelector | None = None
    material: MaterialOverrides | None = None
    shovel: ShovelField = None
    intervals: IntervalsField = False


@dataclass(frozen=True)
class ArrowBatch:
    """A decoded Arrow request."""

    windows: list[WindowIn]
    options: BatchOptions


def wants_arrow(accept: str | None) -> bool:
    """Whether an ``Accept`` header asks for the Arrow stream (JSON otherwise)."""
    if not accept:
        return False
    return any(
        part.split(";", 1)[0].strip().lower() == ARROW_MEDIA_TYPE for part in accept.split(",")
    )


def _path(loc: Sequence[int | str]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _invalid(errors: list[FieldError]) -> InvalidInput:
    detail = "; ".join(f"{e.field}: {e.message}" for e in errors[:5])
    return InvalidInput(errors[0].field, detail, errors=errors)


def _options(schema: pa.Schema) -> BatchOptions:
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        return BatchOptions()
    try:
        return BatchOptions.model_validate_json(raw)
    except ValidationError as exc:
        raise _invalid(
            [
                FieldError(_path(e["loc"]) or "metadata.hpinn", str(e["msg"]))
                for e in exc.errors(include_url=False)
            ]
        ) from None


@cache
def _scalar_adapter(name: str) -> TypeAdapter[Any]:
    """The validator of one per-window field, as declared on :class:`WindowIn`."""
    info = WindowIn.model_fields[name]
    return TypeAdapter(Annotated[info.annotation, info])  # type: ignore[arg-type]


def _numbers(table: pa.Table, name: str) -> tuple[FloatArray, npt.NDArray[np.bool_] | None]:
    """A numeric column as float64 and its null mask (None without nulls)."""
    column = table.column(name)
    if not (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        raise InvalidInput(
            f"windows.{name}",
            f"column {name} holds {column.type}; it must hold numbers (float64)",
        )
    combined = column.combine_chunks() if column.num_chunks != 1 else column.chunk(0)
    nulls = None
    if combined.null_count:
        nulls = np.asarray(combined.is_null().to_numpy(zero_copy_only=False), dtype=bool)
        combined = combined.fill_null(0)
    values = np.array(combined.to_numpy(zero_copy_only=False), dtype=np.float64)  # writable
    return values, nulls


def _locate(row: int, starts: FloatArray | npt.NDArray[np.int64]) -> tuple[int, int]:
    """(window, sample within it) of a row."""
    window = int(np.searchsorted(starts, row, side="right")) - 1
    return window, row - int(starts[window])


def _window_index(table: pa.Table) -> npt.NDArray[np.int64]:
    """The first row of each window (and the row count at the end)."""
    if "window" not in table.column_names:
        raise InvalidInput("windows.window", "the table needs a window column (integers from 0)")
    column = table.column("window")
    if not pa.types.is_integer(column.type):
        raise InvalidInput("windows.window", f"column window holds {column.type}: integers")
    if column.null_count:
        raise InvalidInput("windows.window", "column window holds nulls")
    ids = np.asarray(column.to_numpy(), dtype=np.int64)
    if ids.size == 0:
        raise InvalidInput("windows", "the table has no rows: send at least one window")
    steps = np.diff(ids)
    bad = np.flatnonzero((steps != 0) & (steps != 1))
    if ids[0] != 0 or bad.size:
        row = 0 if ids[0] != 0 else int(bad[0]) + 1
        raise InvalidInput(
            "windows.window",
            f"row {row}: window {int(ids[row])} out of order; number the windows 0, 1, 2, … "
            "in request order, each window's rows together",
        )
    return np.concatenate([[0], np.flatnonzero(steps) + 1, [ids.size]]).astype(np.int64)


def read_batch(body: bytes) -> ArrowBatch:
    """Decode an Arrow request (module docstring) into windows and options.

    Raises:
        InvalidInput: not an Arrow stream, an unknown or mistyped column, a null or non-finite
            number (``windows[i].field[j]``), a per-window value that changes within its
            window or is invalid (``windows[i].dt``), invalid ``hpinn`` metadata.
    """
    try:
        table = pa.ipc.open_stream(pa.BufferReader(body)).read_all()
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise InvalidInput(
            "body", f"the body is not an Arrow IPC stream ({ARROW_MEDIA_TYPE}): {exc}"
        ) from None
    unknown = [c for c in table.column_names if c not in _COLUMNS]
    if unknown:
        raise InvalidInput(
            f"windows.{unknown[0]}",
            f"unknown column {unknown[0]}; the columns are {', '.join(_COLUMNS)}",
        )
    if len(set(table.column_names)) != len(table.column_names):
        raise InvalidInput("windows", "the table names a column twice")
    options = _options(table.schema)
    bounds = _window_index(table)
    starts, n_windows = bounds[:-1], len(bounds) - 1
    fields: list[dict[str, Any]] = [{} for _ in range(n_windows)]
    for name in (*_REQUIRED, *_OPTIONAL):
        if name not in table.column_names:
            if name in _REQUIRED:
                raise InvalidInput(f"windows[0].{name}", f"the table needs a {name} column")
            continue
        values, nulls = _numbers(table, name)
        given = np.ones(n_windows, dtype=bool)
        if nulls is not None:
            null_rows = np.add.reduceat(nulls.astype(np.int64), starts)
            whole = null_rows == np.diff(bounds)
            given = ~whole if name in _OPTIONAL else given
            partial = np.flatnonzero(nulls & ~np.repeat(~given, np.diff(bounds)))
            if partial.size:
                i, j = _locate(int(partial[0]), starts)
                raise InvalidInput(f"windows[{i}].{name}[{j}]", "Input should be a valid number")
        finite = np.isfinite(values)
        if nulls is not None:
            finite |= nulls
        if not finite.all():
            i, j = _locate(int(np.flatnonzero(~finite)[0]), starts)
            raise InvalidInput(f"windows[{i}].{name}[{j}]", "Input should be a finite number")
        for i in range(n_windows):
            if given[i]:
                fields[i][name] = values[bounds[i] : bounds[i + 1]]
    lengths = np.diff(bounds)
    owner = np.repeat(np.arange(n_windows), lengths)
    for name in _SCALARS:
        if name not in table.column_names:
            continue
        column = table.column(name).combine_chunks()
        firsts = column.take(pa.array(starts))
        expanded = firsts.take(pa.array(owner))
        same = pc.or_(
            pc.fill_null(pc.equal(column, expanded), False),
            pc.and_(pc.is_null(column), pc.is_null(expanded)),
        )
        if not pc.all(same).as_py():
            row = int(np.flatnonzero(~np.asarray(same.to_numpy(zero_copy_only=False)))[0])
            raise InvalidInput(
                f"windows[{int(owner[row])}].{name}",
                f"{name} must be the same on every row of a window (one value per window)",
            )
        adapter = _scalar_adapter(name)
        for i, value in enumerate(firsts.to_pylist()):
            if value is None:
                continue
            try:
                fields[i][name] = adapter.validate_python(value)
            except ValidationError as exc:
                message = str(exc.errors(include_url=False)[0]["msg"])
                raise InvalidInput(f"windows[{i}].{name}", message) from None
    # WindowIn.model_construct(**f) of each window (the values checked above), without its
    # per-field default handling: ~25 µs a window
    windows = [
        render.record(WindowIn, {name: f.get(name) for name in _WINDOW_FIELDS}, f) for f in fields
    ]
    return ArrowBatch(windows=windows, options=options)


def _column(values: Sequence[Any], lengths: Sequence[int]) -> pa.Array | None:
    """One float64 column of per-window series (null rows for a window without it), or None
    when no window has it."""
    if all(v is None for v in values):
        return None
    if any(v is None for v in values):
        flat = np.concatenate(
            [
                np.full(n, np.nan) if v is None else np.asarray(v, dtype=np.float64)
                for v, n in zip(values, lengths, strict=True)
            ]
        )
        mask = np.repeat([v is None for v in values], lengths)
        return pa.array(flat, mask=mask)
    return pa.array(np.concatenate([np.asarray(v, dtype=np.float64) for v in values]))


_METADATA_OMITS: dict[type[BaseModel], frozenset[str]] = {
    WindowResult: frozenset(OUTPUT_ARRAYS),
    LatentInterval: frozenset({"lower", "upper"}),
}
"""What the response's metadata leaves out: the series (the table's columns)."""


def write_batch(
    out: BatchPredictionOut, *, fragments: Mapping[int, orjson.Fragment] | None = None
) -> bytes:
    """The Arrow response of a batch (module docstring); ``fragments``: the text of records
    already written, for the metadata (:func:`render.dumps`)."""
    lengths = [w.steps for w in out.windows]
    columns: dict[str, pa.Array] = {
        "window": pa.array(np.repeat(np.arange(len(lengths), dtype=np.int32), lengths))
    }
    for name in OUTPUT_ARRAYS:
        column = _column([getattr(w, name) for w in out.windows], lengths)
        if column is not None:
            columns[name] = column
    for name in INTERVAL_LATENTS:
        intervals = [getattr(w, f"{name}_interval") for w in out.windows]
        for side in ("lower", "upper"):
            column = _column(
                [None if iv is None else getattr(iv, side) for iv in intervals], lengths
            )
            if column is not None:
                columns[f"{name}_{side}"] = column
    # the text of out.model_dump_json(exclude=...) of the series and the intervals' bounds
    meta = render.dumps(out, omit=_METADATA_OMITS, fragments=fragments)
    table = pa.table(columns).replace_schema_metadata({METADATA_KEY: meta})
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as writer:
        writer.write_table(table)
    return bytes(sink.getvalue().to_pybytes())
