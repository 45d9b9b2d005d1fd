"""The count of overlapping lifespans of one application, for its background services.

The same app may be started more than once, even overlapping (a test client inside another,
an ASGI tool that runs its own lifespan). A background service of the app (the execution
queues, the run writer, the WAL checkpointer) must stop only when the last of those runs
closes, and accept work again when one starts after a shutdown. Each service keeps one
:class:`LifespanCount` and calls it under its own lock.
"""

from __future__ import annotations

__all__ = ["LifespanCount"]


class LifespanCount:
    """How many runs of the lifespan are open; not thread-safe on its own (call it under the
    owner's lock)."""

    def __init__(self) -> None:
        self._open = 0
        self.closed = False
        """True after the last open run left, until the next :meth:`enter`."""

    def enter(self) -> None:
        """One run more; the service accepts work again."""
        self._open += 1
        self.closed = False

    def leave(self) -> bool:
        """One run less. Returns True when it was the last one: the service is now closed and
        the caller stops it."""
        self._open = max(0, self._open - 1)
        if self._open > 0:
            return False
        self.closed = True
        return True
