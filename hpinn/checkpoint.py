"""Model checkpoints: safetensors weights plus a JSON manifest, verified by sha256.

One module (over 400 lines): the manifest schema, the writer, the verifier and the loader are
one file format and change together (`FORMAT_VERSION`).

A checkpoint is a directory::

    <checkpoint>/
      manifest.json        what the weights are (see `Manifest`), UTF-8 JSON
      model.safetensors    the model's ``state_dict`` (parameters and buffers, incl. the
                           normalisation statistics), safetensors format

Nothing is ever pickled and nothing is read with ``torch.load``: safetensors holds raw
tensors only, so an untrusted checkpoint cannot run code. Loading always recomputes the
sha256 of ``model.safetensors`` and compares it with ``manifest.weights_sha256`` before the
weights are parsed; a mismatch raises `CheckpointError` naming both digests.

Public API:

* `Manifest` – the validated manifest (pydantic, frozen, unknown keys rejected).
* `save_checkpoint` – write a model and its manifest (atomically: a temporary directory
  renamed into place).
* `read_manifest`, `parse_manifest` – read and validate a manifest (file/directory, or
  bytes/str/dict, e.g. from an upload).
* `set_uncertainty` – store (or remove) the latent-interval calibration in a manifest.
* `verify`, `verify_files` – check the weights against the manifest's sha256.
* `load_state` – the verified manifest and tensors, without building a model.
* `load_checkpoint` (alias `load_checkpoint_dir`) – rebuild the model with
  `hpinn.models.build_model` and load its weights -> `LoadedCheckpoint`.
* `default_checkpoint_path` – the HPINN checkpoint shipped inside the package.

Exceptions::

    ValueError
     └── CheckpointError      bad directory, manifest, digest or weights
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import torch
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
)
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

import hpinn
from hpinn.physics.config import MaterialConfig, ShovelConfig

__all__ = [
    "FORMAT_VERSION",
    "MANIFEST_FILE",
    "WEIGHTS_FILE",
    "CheckpointError",
    "CheckpointState",
    "LoadedCheckpoint",
    "Manifest",
    "default_checkpoint_path",
    "load_checkpoint",
    "load_checkpoint_dir",
    "load_state",
    "parse_manifest",
    "read_manifest",
    "save_checkpoint",
    "set_uncertainty",
    "sha256_bytes",
    "verify",
    "verify_files",
]

FORMAT_VERSION = 1
"""Version of the on-disk layout; bumped when a reader of the old layout would misread it."""

MANIFEST_FILE = "manifest.json"
WEIGHTS_FILE = "model.safetensors"

_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_DEFAULT_NAME = "wk55-hpinn"


class CheckpointError(ValueError):
    """A checkpoint directory, manifest, digest or weights file is unusable.

    The message names the file (and key) at fault and what to do about it.
    """


class _HasToDict(Protocol):
    def to_dict(self) -> dict[str, Any]: ...


class Manifest(BaseModel):
    """The validated content of ``manifest.json``.

    Attributes:
        kind: model kind understood by `hpinn.models.build_model` (``"hpinn"``, ``"lstm"``,
            ``"analytical"``, ``"delan"``).
        name: model name (registry key), e.g. ``"wk55-hpinn"``.
        version: version label within ``name``, e.g. ``"1"`` or a date.
        format_version: `FORMAT_VERSION` of the writer.
        architecture: the model's config dict (``hpinn.models.model_config_dict``).
        normalisation: the normalisation statistics dict (also stored as buffers).
        shovel: ``ShovelConfig.to_dict()`` of the shovel the model was trained for.
        material: ``MaterialConfig.to_dict()`` of the training material.
        data_fingerprint: sha256 fingerprint of the training dataset.
        metrics: evaluation figures (e.g. ``{"validation": ..., "test": ...}``).
        weights_sha256: lower-case hex sha256 of ``model.safetensors``.
        created_at: UTC creation time (ISO 8601 in the file).
        hpinn_version: ``hpinn.__version__`` of the writer.
        training: hyper-parameters, seed, epochs, wall time, ... of the run.
        uncertainty: optional latent-interval calibration (`hpinn.uncertainty.Calibration`,
            written by ``hpinn calibrate``); absent (None) in an uncalibrated checkpoint and
            then left out of the JSON, so an old manifest dumps, and hashes, as before.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: str = Field(min_length=1)
    name: str = Field(min_length=1)
    version: str = Field(min_length=1)
    format_version: int
    architecture: dict[str, Any]
    normalisation: dict[str, Any]
    shovel: dict[str, Any]
    material: dict[str, Any]
    data_fingerprint: str
    metrics: dict[str, Any]
    weights_sha256: str
    created_at: datetime
    hpinn_version: str
    training: dict[str, Any]
    uncertainty: dict[str, Any] | None = None

    @model_serializer(mode="wrap")
    def _drop_absent_uncertainty(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data: dict[str, Any] = handler(self)
        if data.get("uncertainty", 0) is None:
            del data["uncertainty"]
        return data

    @field_validator("format_version")
    @classmethod
    def _known_format(cls, value: int) -> int:
        if value != FORMAT_VERSION:
            raise ValueError(
                f"format_version {value} is not supported by this hpinn "
                f"(it reads format_version {FORMAT_VERSION}); re-export the checkpoint"
            )
        return value

    @field_validator("weights_sha256")
    @classmethod
    def _hex_digest(cls, value: str) -> str:
        if not _SHA256.match(value):
            raise ValueError("weights_sha256 must be 64 lower-case hex digits (sha256)")
        return value

    def to_json(self) -> str:
        """The manifest as indented JSON text (what `save_checkpoint` writes)."""
        return self.model_dump_json(indent=2)


@dataclass(frozen=True)
class CheckpointState:
    """A verified manifest with its raw tensors (no model built).

    Attributes:
        manifest: the validated manifest.
        tensors: name -> tensor, exactly as stored in ``model.safetensors``.
    """

    manifest: Manifest
    tensors: dict[str, torch.Tensor]


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A model rebuilt from a checkpoint, in eval mode.

    Attributes:
        model: the `nn.Module` built by ``hpinn.models.build_model`` with the weights loaded.
        manifest: the validated manifest.
        path: the checkpoint directory.
    """

    model: nn.Module
    manifest: Manifest
    path: Path


def sha256_bytes(data: bytes) -> str:
    """Lower-case hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def _as_dict(value: Mapping[str, Any] | _HasToDict, what: str) -> dict[str, Any]:
    if isinstance(value, Mapping):
        return dict(value)
    to_dict = getattr(value, "to_dict", None)
    if callable(to_dict):
        result = to_dict()
        if isinstance(result, dict):
            return result
    raise CheckpointError(f"{what} must be a mapping or have to_dict() -> dict, got {type(value)}")


def _jsonable(value: Any, what: str) -> Any:
    """Round-trip through JSON so that what is saved is exactly what is read back."""
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"{what} must be JSON-serialisable without NaN/Inf: {exc}") from exc


def save_checkpoint(
    model: nn.Module,
    directory: str | os.PathLike[str],
    *,
    kind: str,
    name: str,
    version: str,
    architecture: Mapping[str, Any],
    normalisation: Mapping[str, Any],
    shovel: Mapping[str, Any] | _HasToDict,
    material: Mapping[str, Any] | _HasToDict,
    data_fingerprint: str,
    metrics: Mapping[str, Any],
    training: Mapping[str, Any],
    overwrite: bool = True,
) -> Manifest:
    """Write ``model`` as a checkpoint directory and return its manifest.

    The weights are the model's ``state_dict()`` (parameters and buffers), detached, made
    contiguous and moved to the CPU; shared storages are copied (safetensors refuses
    aliases). The directory is written under a temporary name next to ``directory`` and
    renamed into place, so a reader never sees half a checkpoint.

    Args:
        model: the module to save.
        directory: the checkpoint directory to create.
        kind, name, version, architecture, normalisation, shovel, material,
            data_fingerprint, metrics, training: the manifest fields (see `Manifest`);
            ``shovel``/``material`` may be config objects with ``to_dict()``.
        overwrite: replace an existing ``directory`` (else `CheckpointError`).

    Returns:
        The manifest that was written.
    """
    target = Path(directory)
    if target.exists() and not overwrite:
        raise CheckpointError(f"{target} exists; pass overwrite=True or choose another directory")
    tensors = {
        key: value.detach().to("cpu").contiguous().clone()
        for key, value in model.state_dict().items()
    }
    try:
        blob = st_save(tensors)
    except (SafetensorError, ValueError, TypeError) as exc:
        raise CheckpointError(
            f"cannot serialise the weights of {type(model).__name__}: {exc}"
        ) from exc
    manifest = Manifest(
        kind=kind,
        name=name,
        version=version,
        format_version=FORMAT_VERSION,
        architecture=_jsonable(dict(architecture), "architecture"),
        normalisation=_jsonable(dict(normalisation), "normalisation"),
        shovel=_jsonable(_as_dict(shovel, "shovel"), "shovel"),
        material=_jsonable(_as_dict(material, "material"), "material"),
        data_fingerprint=data_fingerprint,
        metrics=_jsonable(dict(metrics), "metrics"),
        weights_sha256=sha256_bytes(blob),
        created_at=datetime.now(UTC),
        hpinn_version=hpinn.__version__,
        training=_jsonable(dict(training), "training"),
    )
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
    try:
        (tmp / WEIGHTS_FILE).write_bytes(blob)
        (tmp / MANIFEST_FILE).write_text(manifest.to_json() + "\n", encoding="utf-8")
        if target.exists():
            old = target.with_name(f".{target.name}.old-{os.getpid()}")
            target.rename(old)
            tmp.rename(target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return manifest


def _directory(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    if p.is_file() and p.name in (MANIFEST_FILE, WEIGHTS_FILE):
        p = p.parent
    if not p.is_dir():
        raise CheckpointError(
            f"checkpoint {p} is not a directory; a checkpoint is a directory holding "
            f"{MANIFEST_FILE} and {WEIGHTS_FILE}"
        )
    return p


def parse_manifest(data: bytes | str | Mapping[str, Any], *, source: str = "manifest") -> Manifest:
    """Validate a manifest given as JSON bytes/text or an already-parsed mapping.

    Args:
        data: the manifest content.
        source: a name for the manifest in error messages (e.g. the file or upload field).

    Raises:
        CheckpointError: naming ``source``, each invalid key and the reason.
    """
    if isinstance(data, bytes | str):
        try:
            obj = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise CheckpointError(f"{source} is not valid UTF-8 JSON: {exc}") from exc
    else:
        obj = dict(data)
    if not isinstance(obj, dict):
        raise CheckpointError(f"{source} must hold a JSON object, got {type(obj).__name__}")
    try:
        return Manifest.model_validate(obj)
    except ValidationError as exc:
        problems = "; ".join(
            f"key '{'.'.join(str(p) for p in err['loc']) or '<root>'}': {err['msg']}"
            for err in exc.errors()
        )
        raise CheckpointError(f"{source} is invalid: {problems}") from None


def read_manifest(path: str | os.PathLike[str]) -> Manifest:
    """Read and validate the manifest of the checkpoint directory ``path``.

    ``path`` may also be the ``manifest.json`` file itself. The weights are not read: use
    `verify` to check them.
    """
    p = Path(path)
    file = p if p.is_file() and p.name == MANIFEST_FILE else _directory(p) / MANIFEST_FILE
    if not file.is_file():
        raise CheckpointError(f"{file} is missing; a checkpoint directory needs {MANIFEST_FILE}")
    return parse_manifest(file.read_bytes(), source=str(file))


def set_uncertainty(
    path: str | os.PathLike[str], uncertainty: Mapping[str, Any] | None
) -> Manifest:
    """Rewrite the manifest of the checkpoint at ``path`` with ``uncertainty`` (None removes
    it); the weights and every other key are unchanged. Written atomically (temporary file
    renamed into place). Returns the new manifest."""
    current = read_manifest(path)
    updated = current.model_copy(
        update={
            "uncertainty": None
            if uncertainty is None
            else _jsonable(dict(uncertainty), "uncertainty")
        }
    )
    manifest = parse_manifest(updated.to_json(), source="uncertainty")
    file = _directory(path) / MANIFEST_FILE
    tmp = file.with_name(f".{MANIFEST_FILE}.{os.getpid()}")
    tmp.write_text(manifest.to_json() + "\n", encoding="utf-8")
    tmp.replace(file)
    return manifest


def verify_files(manifest: bytes | str | Mapping[str, Any] | Manifest, weights: bytes) -> Manifest:
    """Validate ``manifest`` and check that ``weights`` hash to its ``weights_sha256``.

    For uploads held in memory (the service). Also checks that the weights parse as
    safetensors.

    Raises:
        CheckpointError: invalid manifest, digest mismatch (expected vs actual), or a
            weights blob that is not safetensors.
    """
    m = manifest if isinstance(manifest, Manifest) else parse_manifest(manifest)
    actual = sha256_bytes(weights)
    if actual != m.weights_sha256:
        raise CheckpointError(
            f"{WEIGHTS_FILE} does not match the manifest: expected sha256 "
            f"{m.weights_sha256}, actual {actual}; the file is corrupt or belongs to "
            "another manifest"
        )
    _parse_weights(weights, WEIGHTS_FILE)
    return m


def _parse_weights(blob: bytes, source: str) -> dict[str, torch.Tensor]:
    try:
        return st_load(blob)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{source} is not a valid safetensors file: {exc}") from exc


def _read_verified(path: str | os.PathLike[str]) -> tuple[Manifest, bytes, Path]:
    directory = _directory(path)
    manifest = read_manifest(directory)
    weights_file = directory / WEIGHTS_FILE
    if not weights_file.is_file():
        raise CheckpointError(f"{weights_file} is missing; a checkpoint needs {WEIGHTS_FILE}")
    blob = weights_file.read_bytes()
    actual = sha256_bytes(blob)
    if actual != manifest.weights_sha256:
        raise CheckpointError(
            f"{weights_file} does not match {directory / MANIFEST_FILE}: expected sha256 "
            f"{manifest.weights_sha256}, actual {actual}; the file is corrupt or was replaced"
        )
    return manifest, blob, directory


def verify(path: str | os.PathLike[str]) -> Manifest:
    """Check the checkpoint directory ``path``: manifest valid, weights match its sha256.

    Returns:
        The validated manifest.

    Raises:
        CheckpointError: naming the file and, for a digest mismatch, expected vs actual.
    """
    manifest, blob, directory = _read_verified(path)
    _parse_weights(blob, str(directory / WEIGHTS_FILE))
    return manifest


def load_state(path: str | os.PathLike[str]) -> CheckpointState:
    """The verified manifest and raw tensors of a checkpoint, without building a model."""
    manifest, blob, directory = _read_verified(path)
    return CheckpointState(manifest, _parse_weights(blob, str(directory / WEIGHTS_FILE)))


def load_checkpoint(
    path: str | os.PathLike[str], *, dtype: torch.dtype | None = None
) -> LoadedCheckpoint:
    """Verify a checkpoint, rebuild its model and load the weights (strictly).

    The model is rebuilt with ``hpinn.models.build_model(kind, architecture, shovel,
    material, normalisation)`` from the manifest, then ``load_state_dict(strict=True)``;
    it is returned in eval mode.

    Args:
        path: the checkpoint directory (or its manifest.json).
        dtype: cast the model's floating parameters and buffers to this dtype (default: keep
            the stored dtype).

    Raises:
        CheckpointError: invalid manifest/digest, unknown kind, or weights that do not fit
            the architecture (missing/unexpected keys, wrong shapes, named).
    """
    state = load_state(path)
    directory = _directory(path)
    m = state.manifest
    # deferred: reading and verifying manifests (the service's registry) needs no model classes
    from hpinn.models import build_model

    try:
        shovel = ShovelConfig.from_dict(m.shovel)
        material = MaterialConfig.from_dict(m.material)
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{directory / MANIFEST_FILE}: bad shovel/material: {exc}") from exc
    try:
        model = build_model(m.kind, m.architecture, shovel, material, m.normalisation)
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(
            f"{directory / MANIFEST_FILE}: cannot build a '{m.kind}' model from its "
            f"architecture: {exc}"
        ) from exc
    try:
        model.load_state_dict(state.tensors, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(
            f"{directory / WEIGHTS_FILE} does not fit the '{m.kind}' architecture of the "
            f"manifest: {exc}"
        ) from exc
    if dtype is not None:
        model = model.to(dtype=dtype)
    model.eval()
    return LoadedCheckpoint(model=model, manifest=m, path=directory)


load_checkpoint_dir = load_checkpoint
"""Alias of `load_checkpoint` for the service (which unpacks uploads into a directory)."""


def default_checkpoint_path() -> Path:
    """The directory of the HPINN checkpoint shipped with the package (WK-55, 10 % noise).

    See docs/results.md for how it was trained and how to reproduce it with ``hpinn train``.
    """
    return Path(__file__).resolve().parent / "checkpoints" / _DEFAULT_NAME
