"""JSON bodies of prediction responses, written by orjson straight from numpy arrays.

The response records of a prediction (:class:`~app.predictions.schemas.WindowResult` and the
models around it) are built from the service's own checked values with ``model_construct``;
their output series may be float64 numpy arrays (``service.window_result(as_arrays=True)``)
instead of Python lists. :func:`dumps` writes such a record as pydantic's ``model_dump_json``
writes the same record with lists — the same fields in the same order, the same text for every
value: floats in their shortest round-trip form (``1e+16``, ``-0.0``), a ``float`` field given
an integer as ``1.0``, UTC date-times with ``Z``, non-finite numbers as ``null``
(``tests/app/test_serving_path.py`` compares the bytes) — without a Python float object and a
pydantic serializer call per sample; orjson walks the records itself, its ``default`` hook
giving each record's fields (:func:`_record`).
"""

from __future__ import annotations

import types
import typing
from collections.abc import Collection, Iterable, Mapping
from functools import lru_cache
from typing import Any, TypeVar

import orjson
from pydantic import BaseModel

__all__ = ["construct", "dumps", "record"]

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_UTC_Z


def _is_float(annotation: Any) -> bool:
    """``float`` or ``float | None``: a scalar field pydantic writes as a float."""
    if annotation is float:
        return True
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return args == [float]
    return False


@lru_cache(maxsize=64)
def _fields(cls: type[BaseModel]) -> tuple[tuple[str, bool], ...]:
    """The fields of ``cls`` in order, each with whether it is a scalar float."""
    return tuple((name, _is_float(f.annotation)) for name, f in cls.model_fields.items())


@lru_cache(maxsize=64)
def _plan(cls: type[BaseModel]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The field names of ``cls`` in order, and those of its scalar float fields."""
    fields = _fields(cls)
    return tuple(name for name, _ in fields), tuple(name for name, f in fields if f)


def _record(value: Any) -> dict[str, Any]:
    """orjson's ``default``: a record's fields in declaration order (its ``__dict__`` as it is
    when that holds exactly them, as :func:`construct` and validation build it; else copied in
    order), a scalar float field given another number type as a ``float`` (pydantic writes
    ``1`` in a float field as ``1.0``). orjson writes the values itself — numpy arrays, lists,
    nested records through this function again — in one C pass over the tree."""
    if not isinstance(value, BaseModel):
        raise TypeError(f"{type(value).__name__} is not JSON serialisable")
    names, floats = _plan(type(value))
    out = value.__dict__
    if tuple(out) != names:
        out = {name: getattr(value, name) for name in names}
    copied = out is not value.__dict__
    for name in floats:
        v = out[name]
        if v is not None and type(v) is not float:
            if not copied:
                out, copied = dict(out), True
            out[name] = float(v)
    return out


_M = TypeVar("_M", bound=BaseModel)

_setattr = object.__setattr__

_NAMES: dict[type[BaseModel], tuple[str, ...]] = {}
"""The field names of each model class :func:`construct` built (``cls.model_fields`` is a
deprecation-checking descriptor of ~0.5 µs a read; read once per class)."""


def _names(cls: type[BaseModel]) -> tuple[str, ...]:
    names = _NAMES.get(cls)
    if names is None:
        names = _NAMES[cls] = tuple(cls.__pydantic_fields__)
    return names


def construct(cls: type[_M], **values: Any) -> _M:
    """``cls.model_construct(**values)`` for values that name every field of ``cls`` (the
    service's own checked values, not validated): the same instance — fields set, no extra, no
    private attributes — without ``model_construct``'s per-field default handling (~1.5 µs
    instead of ~3 µs for a 4-field record, ~15 µs less for a window record;
    ``tests/app/test_fast_path.py`` compares the two)."""
    names = _names(cls)
    if len(values) != len(names):
        return cls.model_construct(**values)  # some fields left to their defaults
    if tuple(values) != names:  # the fields in declaration order, as model_construct sets them
        values = {name: values[name] for name in names}
    model = cls.__new__(cls)
    _setattr(model, "__dict__", values)
    _setattr(model, "__pydantic_fields_set__", set(names))
    _setattr(model, "__pydantic_extra__", None)
    _setattr(model, "__pydantic_private__", None)
    return model


def record(cls: type[_M], values: dict[str, Any], fields_set: Iterable[str] | None = None) -> _M:
    """:func:`construct` of ``values`` that hold every field of ``cls`` in declaration order,
    as the caller guarantees (not checked: for the records built per window of a batch);
    ``fields_set``: the fields given (``model_construct``'s ``model_fields_set``; default
    all)."""
    model = cls.__new__(cls)
    _setattr(model, "__dict__", values)
    _setattr(model, "__pydantic_fields_set__", set(values if fields_set is None else fields_set))
    _setattr(model, "__pydantic_extra__", None)
    _setattr(model, "__pydantic_private__", None)
    return model


def dumps(
    model: BaseModel,
    *,
    omit: Mapping[type[BaseModel], Collection[str]] | None = None,
    fragments: Mapping[int, orjson.Fragment] | None = None,
) -> bytes:
    """``model`` as JSON, the text of ``model_dump_json`` (module docstring); ``omit``: per
    record class, fields left out (``model_dump_json(exclude=...)`` of those fields of every
    record of the class); ``fragments``: the JSON text of records of the tree already written
    (by the record's ``id``; the text this function writes for the record, as the caller
    guarantees: ``storage.limits_fragments``), written as it is instead of walking the record."""
    if not omit and not fragments:
        return orjson.dumps(model, default=_record, option=_OPTIONS)
    written = fragments or {}
    left: Mapping[type[BaseModel], Collection[str]] = omit or {}

    def default(value: Any) -> dict[str, Any] | orjson.Fragment:
        text = written.get(id(value))
        if text is not None:
            return text
        out = _record(value)
        left_out = left.get(type(value))
        return {k: v for k, v in out.items() if k not in left_out} if left_out else out

    return orjson.dumps(model, default=default, option=_OPTIONS)
