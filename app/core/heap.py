"""The process's heap policy for serving: the start-up's objects frozen out of the garbage
collector's way once (:func:`settle_heap`), and the cyclic collector paused while a big
request is computed (:func:`collections_paused`, :class:`BodyPause`). Process-wide runtime
policy: every part of the service shares one count of pauses."""

from __future__ import annotations

import gc
import threading
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager

from starlette.types import Message, Receive, Scope, Send

__all__ = [
    "PAUSE_COLLECTIONS_BYTES",
    "PAUSE_COLLECTIONS_WINDOWS",
    "YOUNG_COLLECTION_THRESHOLD",
    "BodyPause",
    "collections_paused",
    "settle_heap",
]

_HEAP_SETTLED = threading.Event()

YOUNG_COLLECTION_THRESHOLD = 20_000
"""Net new container objects between two young-generation collections once the heap is
settled (Python's default: 700)."""


def settle_heap() -> bool:
    """Move the objects of the process's start-up (the web stack, the ORM, the loaded model:
    a few hundred thousand) out of the garbage collector's way, once per process:
    ``gc.collect()``, then ``gc.freeze()``. Python's full collections traverse every tracked
    object; one of them came every few 1024-window batches and took ~0.3 s, ~17 ms once the
    start-up's objects are frozen (docs/results.md, "Fifth round"). Frozen objects are never
    collected, so the garbage of the start-up is collected first; then the young generation's
    threshold is raised (:func:`_serving_collections`). True when this call settled it (the
    first one)."""
    if _HEAP_SETTLED.is_set():
        return False
    _HEAP_SETTLED.set()
    gc.collect()
    gc.freeze()
    _serving_collections()
    return True


def _serving_collections() -> None:
    """Collect the young generation after :data:`YOUNG_COLLECTION_THRESHOLD` net new
    container objects instead of 700. The requests' objects are freed by their reference
    counts (no reference cycles on the hot path), so a collection finds nothing to free; but
    32 concurrent requests hold ~10^4 records, dicts and lists at any time, and with the
    default threshold every burst of requests crossed it: ~23 young and ~2 middle collections
    per second under 32 clients, each traversing what the requests in flight hold (~0.1 ms
    of CPU per request in all, docs/results.md, "Eighth round: 32 concurrent clients"). With
    this threshold such bursts stay below it; cyclic garbage (an error's traceback) waits at
    most until 20 000 more objects were made."""
    young, middle, old = gc.get_threshold()
    if young and young < YOUNG_COLLECTION_THRESHOLD:
        gc.set_threshold(YOUNG_COLLECTION_THRESHOLD, middle, old)


PAUSE_COLLECTIONS_WINDOWS = 64
"""Requests of at least this many windows are served with the cyclic garbage collector paused
(:func:`collections_paused`)."""
PAUSE_COLLECTIONS_BYTES = 512 * 1024
"""Prediction requests whose body is at least this long (about 70 JSON windows of 120
samples) are served with the collector paused from the body's last byte to the response
(:class:`BodyPause`)."""


class _CollectorPause:
    """Pauses of the garbage collector, counted over threads: the first pause disables it (if it
    was enabled), the last one to end enables it again."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active = 0
        self._disabled = False

    @contextmanager
    def paused(self) -> Iterator[None]:
        with self._lock:
            if self._active == 0:
                self._disabled = gc.isenabled()
                if self._disabled:
                    gc.disable()
            self._active += 1
        try:
            yield
        finally:
            with self._lock:
                self._active -= 1
                if self._active == 0 and self._disabled:
                    self._disabled = False
                    gc.enable()


_PAUSE = _CollectorPause()


@contextmanager
def collections_paused(windows: int) -> Iterator[None]:
    """The block with Python's cyclic garbage collector paused when the request holds at least
    :data:`PAUSE_COLLECTIONS_WINDOWS` windows. A big batch allocates ~10^5 container objects
    (records, dicts, arrays' owners) that all live until its response is sent: without the
    pause they trigger ~100 young-generation collections per 1024 windows, each traversing
    what the request built so far, and all of it freed by reference counting at the end
    anyway. Process-wide (other threads' cyclic garbage waits for the end of the pause, a
    second at most); nested and concurrent pauses are counted."""
    if windows < PAUSE_COLLECTIONS_WINDOWS:
        yield
        return
    with _PAUSE.paused():
        yield


class BodyPause:
    """:func:`collections_paused` for the part of one prediction request that only computes —
    from its body's last byte to the start of its response: parsing, the prediction, the
    rendering — when its declared ``Content-Length`` is at least
    :data:`PAUSE_COLLECTIONS_BYTES` (a JSON parse of a big batch alone builds ~10^4 lists and
    records: ~40 young-generation collections per 1024 windows without the pause). Neither a
    slow upload nor a slow reader of the response holds the pause. Use: ``with
    BodyPause(scope) as pause:`` then the app called with ``pause.receive(receive)`` and
    ``pause.send(send)``; the pause ends at the latest with the block."""

    def __init__(self, scope: Scope) -> None:
        declared = 0
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                declared = int(value) if value.isdigit() else 0
                break
        self.big = declared >= PAUSE_COLLECTIONS_BYTES
        self._held: AbstractContextManager[None] | None = None

    def __enter__(self) -> BodyPause:
        return self

    def __exit__(self, *exc: object) -> None:
        self._end()

    def _end(self) -> None:
        held, self._held = self._held, None
        if held is not None:
            held.__exit__(None, None, None)

    def receive(self, receive: Receive) -> Receive:
        """``receive`` that starts the pause once the whole body has arrived."""
        if not self.big:
            return receive

        async def received() -> Message:
            message = await receive()
            last = message["type"] == "http.request" and not message.get("more_body", False)
            if last and self._held is None:
                held = _PAUSE.paused()
                held.__enter__()
                self._held = held
            return message

        return received

    def send(self, send: Send) -> Send:
        """``send`` that ends the pause when the response starts."""
        if not self.big:
            return send

        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                self._end()
            await send(message)

        return sending
