"""In-memory cache of loaded models (Predictors), shared by the requests of one process.

Hot reload: a request resolves its model selection (alias -> version) in the database on every
call, then asks the cache for that version. Moving an alias therefore takes effect on the very
next request, with no restart: the new version is loaded on first use (or warmed right after
the move by the registry router) and the least-recently-used one is dropped when the cache is
full. Entries are keyed by a version's full identity: the weights' sha256, the kind and the
sha256 of its canonical manifest (:func:`manifest_digest`; material, shovel, normalisation and
architecture all live there), so the same checkpoint registered twice, or in two apps of one
test process, is loaded once, while a version with the same weights but another manifest gets
its own model.

Each entry carries a lock: ``Predictor.predict`` is called by one thread at a time per model
(torch parallelises inside a call), while different models run concurrently.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.core.errors import ServiceUnavailable
from hpinn.checkpoint import CheckpointError
from hpinn.inference import Predictor, WindowInput, WindowPrediction

_log = logging.getLogger("hpinn.service.models")

__all__ = ["CacheKey", "LoadedModel", "ModelCache", "manifest_digest"]

CacheKey = tuple[str, str, str]
"""(weights sha256, kind, manifest digest)."""


def manifest_digest(manifest: Mapping[str, Any]) -> str:
    """sha256 of a manifest's canonical JSON (sorted keys, no whitespace)."""
    text = json.dumps(manifest, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode("ascii")).hexdigest()


@dataclass
class LoadedModel:
    """A loaded version: the predictor and the lock serialising its calls."""

    sha256: str
    kind: str
    path: Path
    predictor: Predictor
    manifest_sha256: str = ""
    warmed: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)

    def predict(
        self, windows: Sequence[WindowInput], material: Any = None
    ) -> list[WindowPrediction]:
        """One vectorised forward pass over ``windows`` (serialised per model); a model that
        has served a call counts as warmed."""
        with self.lock:
            out = self.predictor.predict(windows, material)
            self.warmed = True
            return out

    def warm(self) -> None:
        """Run the predictor's warm-up pass once."""
        with self.lock:
            if not self.warmed:
                self.predictor.warmup()
                self.warmed = True


class ModelCache:
    """LRU cache of loaded model versions (see the module docstring).

    Args:
        capacity: most versions kept loaded.
        threads: ``torch.set_num_threads`` applied when the first model loads (None: keep).
    """

    def __init__(self, *, capacity: int = 4, threads: int | None = None) -> None:
        if capacity < 1:
            raise ValueError(f"ModelCache capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.threads = threads
        self._entries: OrderedDict[CacheKey, LoadedModel] = OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict[CacheKey, threading.Lock] = {}
        self._fetchers: dict[Path, Callable[[Path], object]] = {}

    def add_fetcher(self, data_dir: Path, fetch: Callable[[Path], object]) -> None:
        """Have a version's files under ``data_dir`` fetched by ``fetch(path)`` (the artifact
        store) when they are missing locally (``HPINN_ARTIFACTS_URL=db``: another replica
        registered the version)."""
        self._fetchers[Path(data_dir)] = fetch

    def __len__(self) -> int:
        return len(self._entries)

    def keys(self) -> list[CacheKey]:
        """The (sha256, kind, manifest digest) of the loaded versions, least recently used
        first."""
        with self._lock:
            return list(self._entries)

    def is_loaded(self, sha256: str, kind: str, manifest_sha256: str | None = None) -> bool:
        return self.peek(sha256=sha256, kind=kind, manifest_sha256=manifest_sha256) is not None

    def peek(
        self, *, sha256: str, kind: str, manifest_sha256: str | None = None
    ) -> LoadedModel | None:
        """The loaded model, if loaded (never loads); without ``manifest_sha256`` any loaded
        model with these weights and kind."""
        with self._lock:
            if manifest_sha256 is not None:
                return self._entries.get((sha256, kind, manifest_sha256))
            for (sha, k, _), entry in self._entries.items():
                if sha == sha256 and k == kind:
                    return entry
            return None

    def for_version(self, version: Any, data_dir: Path) -> LoadedModel:
        """The loaded model of a registry version row (``sha256``, ``kind``, ``manifest``,
        ``storage_path`` relative to ``data_dir``)."""
        # a served snapshot (app.core.serving.ServedVersion) carries its digest: not rehashed
        digest = getattr(version, "manifest_sha256", None) or manifest_digest(version.manifest)
        with self._lock:  # the common case: loaded already, no path built, no look-up
            entry = self._entries.get((version.sha256, version.kind, digest))
            if entry is not None:
                self._entries.move_to_end((version.sha256, version.kind, digest))
                return entry
        path = data_dir / version.storage_path
        fetch = self._fetchers.get(Path(data_dir))
        if (
            fetch is not None
            and not path.exists()
            and not self.is_loaded(version.sha256, version.kind, digest)
        ):
            fetch(path)
        return self.get(sha256=version.sha256, kind=version.kind, path=path, manifest_sha256=digest)

    def get(self, *, sha256: str, kind: str, path: Path, manifest_sha256: str) -> LoadedModel:
        """The loaded model of identity (``sha256``, ``kind``, ``manifest_sha256``), loading
        (and verifying) ``path`` if needed.

        Raises:
            ServiceUnavailable: the stored checkpoint cannot be loaded (missing files, digest
                mismatch: the registry's files were altered); the problem is named, the path
                is logged, not returned.
        """
        key = (sha256, kind, manifest_sha256)
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None:
                self._entries.move_to_end(key)
                return entry
            loading = self._loading.setdefault(key, threading.Lock())
        with loading:  # one loader per key; others wait and then find it loaded
            with self._lock:
                entry = self._entries.get(key)
                if entry is not None:
                    self._entries.move_to_end(key)
                    return entry
            try:
                predictor = Predictor.from_checkpoint(path, threads=self.threads)
            except (CheckpointError, OSError) as exc:
                _log.error("model files at %s cannot be loaded: %s", path, exc)
                raise ServiceUnavailable(
                    "the stored model files of this version cannot be loaded (missing or "
                    "corrupt; the path and cause are in the service log): roll the alias back "
                    "or register the version again"
                ) from exc
            loaded_digest = manifest_digest(predictor.manifest.model_dump(mode="json"))
            if predictor.manifest.weights_sha256 != sha256 or loaded_digest != manifest_sha256:
                _log.error(
                    "model files at %s (weights %s, manifest %s) differ from the registry's "
                    "record (weights %s, manifest %s)",
                    path,
                    predictor.manifest.weights_sha256,
                    loaded_digest,
                    sha256,
                    manifest_sha256,
                )
                raise ServiceUnavailable(
                    "the stored model files of this version differ from what the registry "
                    "recorded (they were replaced); register the version again"
                )
            entry = LoadedModel(
                sha256=sha256,
                kind=kind,
                path=path,
                predictor=predictor,
                manifest_sha256=manifest_sha256,
            )
            with self._lock:
                self._entries[key] = entry
                self._loading.pop(key, None)
                while len(self._entries) > self.capacity:
                    self._entries.popitem(last=False)
            return entry
