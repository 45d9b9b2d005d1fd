"""In-memory cache of loaded models (Predictors), shared by the requests of one process.

Hot reload: a request resolves its model selection (alias -> version) in the database on every
call, then asks the cache for that version. Moving an alias therefore takes effect on the very
next request, with no restart: the new version is loaded on first use (or warmed right after
the move by the registry router) and the least-recently-used one is dropped when the cache is
full. Entries are keyed by the weights' sha256 and kind, so the same checkpoint registered
twice, or in two apps of one test process, is loaded once.

Each entry carries a lock: ``Predictor.predict`` is called by one thread at a time per model
(torch parallelises inside a call), while different models run concurrently.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from app.core.errors import ServiceUnavailable
from hpinn.checkpoint import CheckpointError
from hpinn.inference import Predictor, WindowInput, WindowPrediction

__all__ = ["LoadedModel", "ModelCache"]


@dataclass
class LoadedModel:
    """A loaded version: the predictor and the lock serialising its calls."""

    sha256: str
    kind: str
    path: Path
    predictor: Predictor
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
        self._entries: OrderedDict[tuple[str, str], LoadedModel] = OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict[tuple[str, str], threading.Lock] = {}

    def __len__(self) -> int:
        return len(self._entries)

    def keys(self) -> list[tuple[str, str]]:
        """The (sha256, kind) of the loaded versions, least recently used first."""
        with self._lock:
            return list(self._entries)

    def is_loaded(self, sha256: str, kind: str) -> bool:
        with self._lock:
            return (sha256, kind) in self._entries

    def peek(self, *, sha256: str, kind: str) -> LoadedModel | None:
        """The loaded model, if loaded (never loads)."""
        with self._lock:
            return self._entries.get((sha256, kind))

    def get(self, *, sha256: str, kind: str, path: Path) -> LoadedModel:
        """The loaded model with weights ``sha256``, loading (and verifying) ``path`` if needed.

        Raises:
            ServiceUnavailable: the stored checkpoint cannot be loaded (missing files, digest
                mismatch: the registry's files were altered), naming the path.
        """
        key = (sha256, kind)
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
                raise ServiceUnavailable(f"model files at {path} cannot be loaded: {exc}") from exc
            if predictor.manifest.weights_sha256 != sha256:
                raise ServiceUnavailable(
                    f"model files at {path} have sha256 {predictor.manifest.weights_sha256}, "
                    f"the registry recorded {sha256}; the stored files were replaced"
                )
            entry = LoadedModel(sha256=sha256, kind=kind, path=path, predictor=predictor)
            with self._lock:
                self._entries[key] = entry
                self._loading.pop(key, None)
                while len(self._entries) > self.capacity:
                    self._entries.popitem(last=False)
            return entry
