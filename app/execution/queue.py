"""One execution queue per loaded model version: micro-batching, chunking, admission, deadlines.

One module (over 400 lines): the batcher thread, the admission counters and the deadline
handling share one lock and one queue state; apart they would have to share their internals.

Every prediction of the service (``POST /v1/predictions``, ``POST /v1/predictions:batch``,
``POST /v2/models/.../infer``) validates its windows in the request's own thread, then hands
them to :meth:`Executor.run`, which blocks that thread (never the event loop: the handlers are
synchronous and run in the server's thread pool) until the model has predicted them:

* **A queue and a worker thread per loaded version** (:class:`ModelQueue`). The worker is the
  only caller of the version's ``Predictor.predict``; torch releases the GIL inside the
  forward pass, so the request threads keep parsing, validating and storing meanwhile.
* **Adaptive micro-batching.** The worker takes every queued piece of work that fits one
  forward pass (at most ``batch_max_windows`` windows and ``batch_max_samples`` padded samples,
  the same material override, lengths close enough that padding costs ≤ 25 %) and runs them
  as ONE ``predict`` call. While a forward pass runs, new requests queue up and form the next
  batch, so a loaded server batches without waiting. When the batch is not full the worker
  waits for more while (a) requests arrive faster than ``batch_max_wait_ms`` apart (an
  exponentially weighted mean of the gaps between arrivals), (b) windows answered by the
  latest passes have not been matched by as many new arrivals (clients in a closed loop send
  their next request once answered; answered windows are forgotten ``_HORIZON_WAITS`` waits
  later) and (c) at most ``batch_max_wait_ms`` after the worker was free for this batch (the
  end of the previous pass, or the batch's first arrival when the worker was idle). Without
  (b), the requests one pass answers come back while the next pass runs, so 32 closed-loop
  clients split into two alternating halves of ~15 windows a pass; with it a pass holds the
  ~32 (a window costs the model less in a bigger pass). A lone client, whose one answered
  window is matched by its next request, never waits. A waiting worker is woken when the
  windows it expects have arrived (or the queue fills a pass), not by every arrival.
* **One wake-up per pass for the coroutines.** :meth:`Executor.run_async` (the requests
  served on the event loop) waits on a loop future that the worker resolves with one
  ``loop.call_soon_threadsafe`` for all the requests of a pass (``asyncio.wrap_future`` would
  wake the loop once per request); the deadline is a timer on the loop. Before they are
  woken, what they make of their results can be made once for the whole pass (``settle``:
  the service's results and runs of every request of the pass, checked over all its windows
  at once), each keeping its own outcome or error.
* **Each request keeps its own result.** A batch's predictions are cut back into each
  request's windows. When a merged batch fails (a window the model refuses, a numerical
  failure), its halves are re-run apart, recursively, so only the guilty request gets the
  error, with the window index of *its* body, and the others are still served together.
* **Derivatives completed over the merged windows.** Windows sent without ``psi_dot``,
  ``r_dot``, ``psi_ddot``, ``r_ddot`` get them in the worker, right before the forward pass,
  by ONE :func:`hpinn.inference.complete_derivatives` call over every window of the pass (one
  batched differentiation per length and Δt), instead of one call per request; the request
  gets its completed windows back with its predictions (:meth:`Executor.run_completing`).
* **Chunks, interleaved fairly.** A request is split into chunks of at most
  ``batch_max_windows`` windows and ``batch_max_samples`` samples. A pass takes at most one
  chunk from each request, in this order: a request the previous pass left out, then requests
  not served yet, then the others round robin (a request with chunks left goes to the back). A
  single window arriving while a 64 × 4096-sample batch runs therefore waits for the chunk in
  flight only, and a stream of new requests overtakes a big one by one pass at most.
* **Admission control.** A request of more than ``max_request_samples`` samples in all is
  refused with 422 (:func:`check_request_size`); one that would bring the queued samples of its
  version above ``queue_max_samples`` is shed with 429 and ``Retry-After`` (the queued work
  divided by the measured throughput); a request not done ``deadline_s`` after it started is
  withdrawn (its chunks not yet run are dropped) and answered 503 with ``Retry-After``.

Metrics (``/metrics``): ``hpinn_batch_windows`` (windows per forward pass),
``hpinn_queue_wait_seconds`` (from a request's submission to the start of its first chunk)
and ``hpinn_shed_requests_total{reason}`` (``queue_full``, ``deadline``).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np

from app.core.errors import DeadlineExceeded, InvalidInput, Overloaded, ServiceUnavailable
from app.core.lifespans import LifespanCount
from app.core.metrics import Metrics
from app.registry.runtime import LoadedModel
from hpinn.inference import InputError, WindowInput, WindowPrediction, complete_derivatives
from hpinn.physics.fusion import FusionError

__all__ = [
    "Executed",
    "ExecutionConfig",
    "Executor",
    "ModelQueue",
    "Settle",
    "check_request_size",
]

_log = logging.getLogger("hpinn.service.execution")

_PAD_SLACK = 1.25
"""Most padded samples of a merged batch per real sample (windows are padded to the longest)."""

_HORIZON_WAITS = 5
"""Answered windows are expected back for this many ``batch_max_wait_s`` (a closed-loop
client answers within a few passes; one that left is forgotten after it)."""

_GAP_WEIGHT = 0.2
"""Weight of the newest gap in the mean gap between arrivals."""

_IDLE_S = 60.0
"""A worker with nothing to do for this long ends (a version dropped from the model cache is
then freed); the next request for the version starts a new one."""


class _Retired(Exception):  # noqa: N818
    """The queue's worker ended for idleness between the lookup and the submission."""


_AT_INDEX = re.compile(r"at index \((\d+), (\d+)\)")
_WINDOW_PREFIX = re.compile(r"^window (\d+)")


@dataclass(frozen=True)
class ExecutionConfig:
    """Limits of the execution queues (the ``HPINN_BATCH_*``/``HPINN_QUEUE_*`` settings).

    Attributes:
        batch_max_windows: most windows in one forward pass (and in one chunk of a request).
        batch_max_samples: most padded samples (windows × longest window) in one forward pass.
        batch_max_wait_s: longest a batch waits for more requests after its first arrived.
        queue_max_samples: most samples queued per model version; more is shed with 429.
        deadline_s: a request not predicted this long after it started is answered 503.
    """

    batch_max_windows: int = 64
    batch_max_samples: int = 16384
    batch_max_wait_s: float = 0.020
    queue_max_samples: int = 1 << 20
    deadline_s: float = 30.0


def check_request_size(samples: int, *, limit: int, field_name: str) -> None:
    """Refuse a request of more than ``limit`` samples in all (``HPINN_MAX_REQUEST_SAMPLES``).

    Raises:
        InvalidInput: naming ``field_name`` and the limit.
    """
    if samples > limit:
        raise InvalidInput(
            field_name,
            f"a request holds at most {limit} samples in all windows together "
            f"(HPINN_MAX_REQUEST_SAMPLES), got {samples}; split it into several requests",
        )


class Executed(NamedTuple):
    """A request's windows as predicted (derivatives completed), their predictions and, when
    the request asked for it, ``derive`` of its windows computed with those of the pass, and
    what ``settle`` made of it (:data:`Settle`; None: not settled)."""

    inputs: list[WindowInput]
    predictions: list[WindowPrediction]
    derived: list[Any] | None = None
    settled: Any = None


Derive = Callable[[Sequence[WindowInput]], Sequence[Any]]
"""A per-window quantity of the completed windows (one value per window), computed in the
worker over every window of a pass that asks for the same function (e.g. the rope's pay-out
speed of the drive-limit checks: one batched call instead of one per request)."""


Settle = Callable[[Sequence[Any], Sequence["Executed"]], Sequence[Any]]
"""What the coroutines of a pass make of their results (:meth:`Executor.run_async`), done
once for all the requests of the pass that give the same function, on their event loop,
before they are woken: called with each request's ``context`` and :class:`Executed`, it
returns one value per request (not None), handed back as ``Executed.settled`` (e.g. the
service's results and runs of a whole pass, their checks made over all its windows at once).
If it raises, nothing is settled and each request makes its own."""

_DERIVATIVES = ("psi_dot", "r_dot", "psi_ddot", "r_ddot")


def _completed(windows: Sequence[WindowInput]) -> list[WindowInput]:
    """``windows`` with the derivatives they lack filled in: one
    :func:`hpinn.inference.complete_derivatives` call for all of them (batched per length and
    Δt). Windows that carry all four are returned as they are."""
    missing = [i for i, w in enumerate(windows) if any(getattr(w, n) is None for n in _DERIVATIVES)]
    if not missing:
        return list(windows)
    arrays = []
    for i in missing:
        w = windows[i]
        given = {"psi": np.asarray(w.psi, dtype=np.float64), "r": np.asarray(w.r, dtype=np.float64)}
        for name in _DERIVATIVES:
            value = getattr(w, name)
            if value is not None:
                given[name] = value
        arrays.append(given)
    filled = complete_derivatives(arrays, [float(windows[i].dt) for i in missing])
    out = list(windows)
    for i, full in zip(missing, filled, strict=True):
        out[i] = replace(
            windows[i],
            psi_dot=full["psi_dot"],
            r_dot=full["r_dot"],
            psi_ddot=full["psi_ddot"],
            r_ddot=full["r_ddot"],
        )
    return out


def _derived(batch: Sequence[tuple[_Job, _Chunk]], windows: Sequence[WindowInput]) -> list[Any]:
    """Each request's ``derive`` of its windows, one call per function over all the windows
    of the pass that ask for it (None for the windows of requests that ask for nothing)."""
    out: list[Any] = [None] * len(windows)
    groups: dict[int, tuple[Derive, list[int]]] = {}
    at = 0
    for job, chunk in batch:
        n = len(chunk.windows)
        if job.derive is not None:
            groups.setdefault(id(job.derive), (job.derive, []))[1].extend(range(at, at + n))
        at += n
    for derive, members in groups.values():
        values = derive([windows[i] for i in members])
        for i, value in zip(members, values, strict=True):
            out[i] = value
    return out


@dataclass
class _Chunk:
    offset: int  # index of its first window in the request
    windows: Sequence[WindowInput]
    lengths: list[int]

    @property
    def samples(self) -> int:
        return sum(self.lengths)


_Waiter = tuple[asyncio.AbstractEventLoop, "asyncio.Future[None]"]
"""The event loop of a coroutine waiting for a request and the future it awaits: resolved on
that loop, for every request of a pass at once, once the request's result is set."""


def _wake(jobs: list[_Job]) -> None:
    """On the waiters' loop: settle the jobs that ask for it (:data:`Settle`, once per
    function for all of them), then wake the coroutines of ``jobs`` (their results are set)."""
    groups: dict[int, tuple[Settle, list[_Job]]] = {}
    for job in jobs:
        if (
            job.settle is not None
            and job.waiter is not None
            and not job.waiter[1].done()
            and job.future.done()
            and job.future.exception() is None
        ):
            groups.setdefault(id(job.settle), (job.settle, []))[1].append(job)
    for settle, members in groups.values():
        try:
            values = settle([j.context for j in members], [j.future.result() for j in members])
            if len(values) != len(members):
                raise ValueError(f"settle gave {len(values)} values for {len(members)} requests")
        except Exception:  # the function's own fault: each coroutine makes its own
            _log.exception("settling a pass of %d requests failed", len(members))
            continue
        for job, value in zip(members, values, strict=True):
            job.settled = value
    for job in jobs:
        if job.waiter is not None and not job.waiter[1].done():
            job.waiter[1].set_result(None)


def _expire(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_result(None)


class _Outcome:
    """A coroutine's job result (:meth:`Executor.run_async`): set by the worker, read on the
    loop once the worker has woken it — a ``concurrent.futures.Future`` without the condition
    and lock it builds for threads that block on it (none does here)."""

    __slots__ = ("_done", "_error", "_value")

    def __init__(self) -> None:
        self._done = False
        self._value: Executed | None = None
        self._error: BaseException | None = None

    def done(self) -> bool:
        return self._done

    def set_result(self, value: Executed) -> None:
        self._value = value
        self._done = True

    def set_exception(self, exc: BaseException) -> None:
        self._error = exc
        self._done = True

    def exception(self) -> BaseException | None:
        return self._error

    def result(self, timeout: float | None = None) -> Executed:
        if not self._done:
            raise InvalidStateError("the job is not done")
        if self._error is not None:
            raise self._error
        assert self._value is not None
        return self._value


@dataclass(eq=False)
class _Job:
    """One request's work: its chunks, results and the future its thread waits on."""

    material: Any
    chunks: deque[_Chunk]
    n_windows: int
    samples: int
    submitted: float
    deadline: float
    future: Future[Executed] | _Outcome = field(default_factory=Future)
    results: list[WindowPrediction | None] = field(default_factory=list)
    inputs: list[WindowInput | None] = field(default_factory=list)
    derive: Derive | None = None
    derived: list[Any] = field(default_factory=list)
    waiter: _Waiter | None = None  # a coroutine's wake-up (Executor.run_async)
    settle: Settle | None = None  # made of the result on the waiter's loop (run_async)
    context: Any = None  # the request's argument of ``settle``
    settled: Any = None  # what ``settle`` made of it (None: nothing)
    pending: int = 0  # chunks not yet finished
    started: bool = False
    passed: bool = False  # left out of the latest pass while it had chunks queued
    done: bool = False


def _length(w: WindowInput) -> int:
    return int(np.shape(w.psi)[0])


def _chunks(windows: Sequence[WindowInput], config: ExecutionConfig) -> deque[_Chunk]:
    """Consecutive chunks of at most ``batch_max_windows`` windows and (but for a lone window
    longer than that) ``batch_max_samples`` padded samples."""
    out: deque[_Chunk] = deque()
    start, longest = 0, 0
    lengths: list[int] = []
    for i, w in enumerate(windows):
        n = _length(w)
        grown = max(longest, n) * (len(lengths) + 1)
        if lengths and (
            len(lengths) >= config.batch_max_windows or grown > config.batch_max_samples
        ):
            out.append(_Chunk(offset=start, windows=windows[start:i], lengths=lengths))
            start, longest, lengths = i, 0, []
        lengths.append(n)
        longest = max(longest, n)
    if lengths:
        out.append(_Chunk(offset=start, windows=windows[start:], lengths=lengths))
    return out


def _shifted(exc: BaseException, offset: int) -> BaseException:
    """``exc`` of a chunk re-addressed to the request: window indices moved by ``offset``."""
    if offset == 0:
        return exc
    if isinstance(exc, InputError):
        message = _WINDOW_PREFIX.sub(f"window {exc.window + offset}", str(exc), count=1)
        return InputError(message, window=exc.window + offset, field=exc.field, index=exc.index)
    if isinstance(exc, ValueError):
        match = _AT_INDEX.search(str(exc))
        if match is None:
            return exc
        window = int(match.group(1)) + offset
        message = _AT_INDEX.sub(f"at index ({window}, {match.group(2)})", str(exc))
        if isinstance(exc, FusionError):
            return FusionError(message, system=exc.system + offset, step=exc.step)
        return ValueError(message)
    return exc


class ModelQueue:
    """The queue and worker thread of one loaded model version (module docstring)."""

    def __init__(
        self,
        model: LoadedModel,
        config: ExecutionConfig,
        metrics: Metrics | None,
        *,
        on_exit: Any = None,
    ) -> None:
        self.model = model
        self.config = config
        self.metrics = metrics
        self._on_exit = on_exit
        self._cond = threading.Condition()
        self._jobs: deque[_Job] = deque()
        self._queued_samples = 0
        self._gap = math.inf  # mean gap between arrivals (s)
        self._last_arrival: float | None = None
        self._throughput = 0.0  # samples per second of the forward passes (EWMA)
        # windows answered and not yet matched by an arrival: [answered at, windows] (the
        # clients of a closed loop send their next request once answered)
        self._expected: deque[list[Any]] = deque()
        self._expected_windows = 0
        self._free_since: float | None = None  # end of the latest pass (the worker's free)
        self._settled: list[_Job] = []  # done jobs whose coroutines are still to be woken
        self._waiting = False  # a pass waits for the expected windows (arrivals do not wake it)
        self._closed = False
        self._retired = False
        self.forwards = 0  # forward passes run (tests, benchmarks)
        self.taken = 0  # chunks handed to the model (tests, benchmarks)
        self._thread = threading.Thread(
            target=self._loop, name=f"hpinn-model-{model.sha256[:8]}", daemon=True
        )
        self._thread.start()

    # -- the requests' side ---------------------------------------------------------------

    def retry_after(self) -> int:
        """Seconds after which the queued work should be done (1 ... 60)."""
        with self._cond:
            return self._retry_after_locked()

    def _retry_after_locked(self) -> int:
        if self._throughput <= 0:
            return 1
        return int(min(60, max(1, math.ceil(self._queued_samples / self._throughput))))

    def submit(
        self,
        windows: Sequence[WindowInput],
        material: Any,
        *,
        started: float,
        deadline: float,
        derive: Derive | None = None,
        waiter: _Waiter | None = None,
        settle: tuple[Settle, Any] | None = None,
    ) -> _Job:
        """Queue a request's windows (split into chunks); ``settle``: the function and the
        request's context of :data:`Settle`.

        Raises:
            Overloaded: the queued samples would exceed ``queue_max_samples``.
            ServiceUnavailable: the queue is shut down.
        """
        chunks = _chunks(windows, self.config)
        samples = sum(c.samples for c in chunks)
        job = _Job(
            material=material,
            chunks=chunks,
            n_windows=len(windows),
            samples=samples,
            submitted=time.perf_counter(),
            deadline=deadline,
            results=[None] * len(windows),
            inputs=[None] * len(windows),
            derive=derive,
            derived=[None] * len(windows),
            waiter=waiter,
            future=Future() if waiter is None else _Outcome(),  # a coroutine's: no lock
            settle=settle[0] if settle is not None else None,
            context=settle[1] if settle is not None else None,
            pending=len(chunks),
        )
        with self._cond:
            if self._retired:
                raise _Retired
            if self._closed:
                raise ServiceUnavailable("the service is shutting down; retry on another replica")
            queued = self._queued_samples
            if queued and queued + samples > self.config.queue_max_samples:
                if self.metrics is not None:
                    self.metrics.shed_requests.labels(reason="queue_full").inc()
                raise Overloaded(
                    f"the model's work queue is full ({queued} samples queued, at most "
                    f"{self.config.queue_max_samples}: HPINN_QUEUE_MAX_SAMPLES); retry later",
                    retry_after=self._retry_after_locked(),
                )
            now = job.submitted
            if self._last_arrival is not None:
                gap = now - self._last_arrival
                self._gap = (
                    gap
                    if math.isinf(self._gap)
                    else ((1 - _GAP_WEIGHT) * self._gap + _GAP_WEIGHT * gap)
                )
            self._last_arrival = now
            self._queued_samples += samples
            if not chunks:
                job.done = True
                job.future.set_result(Executed([], [], [] if derive is not None else None))
            else:
                self._jobs.append(job)
                self._arrived_locked(len(windows))
                # a pass waiting for more is woken once the windows it expects are there, not
                # by every arrival (each wake-up is a thread switch and a GIL hand-over)
                if not self._waiting or self._expected_windows <= 0 or self._full_queue_locked():
                    self._cond.notify()
        return job

    def withdraw(self, job: _Job) -> None:
        """Drop the chunks of ``job`` not yet started (its deadline passed)."""
        with self._cond:
            self._finish_locked(job)
        self._wake_settled()

    def close(self) -> None:
        """Stop the worker; queued requests get 503."""
        with self._cond:
            self._closed = True
            for job in list(self._jobs):
                self._finish_locked(job, ServiceUnavailable("the service is shutting down"))
            self._cond.notify_all()
        self._wake_settled()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive() and not self._closed and not self._retired

    # -- the worker's side ----------------------------------------------------------------

    def _finish_locked(self, job: _Job, exc: BaseException | None = None) -> None:
        if job.done:
            return
        job.done = True
        self._queued_samples -= sum(c.samples for c in job.chunks)
        job.chunks.clear()
        if job in self._jobs:
            self._jobs.remove(job)
        if exc is not None and not job.future.done():
            job.future.set_exception(exc)
            if job.waiter is not None:
                self._settled.append(job)

    def _wake_settled(self) -> None:
        """Wake the coroutines of the jobs settled meanwhile: one ``call_soon_threadsafe`` per
        event loop for all of them (a pass of 32 requests wakes the loop once, not 32 times)."""
        with self._cond:
            if not self._settled:
                return
            settled, self._settled = self._settled, []
        by_loop: dict[int, tuple[asyncio.AbstractEventLoop, list[_Job]]] = {}
        for job in settled:
            assert job.waiter is not None
            by_loop.setdefault(id(job.waiter[0]), (job.waiter[0], []))[1].append(job)
        for loop, jobs in by_loop.values():
            with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
                loop.call_soon_threadsafe(_wake, jobs)

    def _fits(self, batch: list[tuple[_Job, _Chunk]], job: _Job, chunk: _Chunk) -> bool:
        if not batch:
            return True
        if job.material != batch[0][0].material:
            return False
        lengths = [n for _, c in batch for n in c.lengths] + chunk.lengths
        if len(lengths) > self.config.batch_max_windows:
            return False
        padded = max(lengths) * len(lengths)
        return padded <= self.config.batch_max_samples and padded <= _PAD_SLACK * sum(lengths)

    def _take_locked(self, batch: list[tuple[_Job, _Chunk]]) -> None:
        """Add to ``batch`` the next chunk of each queued request that fits, round robin."""
        in_batch = {id(j) for j, _ in batch}
        now = time.perf_counter()
        # fair order: a request passed over by the latest pass, then requests not served yet
        # (a single window overtakes the rest of a big batch), then the others round robin
        due = [j for j in self._jobs if j.started and j.passed]
        fresh = [j for j in self._jobs if not j.started]
        rest = [j for j in self._jobs if j.started and not j.passed]
        for job in due + fresh + rest:
            if id(job) in in_batch:
                continue
            if now > job.deadline:  # its thread answers 503 and withdraws it
                continue
            chunk = job.chunks[0]
            if not self._fits(batch, job, chunk):
                continue
            job.chunks.popleft()
            self._queued_samples -= chunk.samples
            self._jobs.remove(job)
            if job.chunks:
                self._jobs.append(job)  # the rest of a big request goes to the back
            if not job.started:
                job.started = True
                if self.metrics is not None:
                    self.metrics.queue_wait.observe(now - job.submitted)
            batch.append((job, chunk))
            self.taken += 1
            in_batch.add(id(job))
            if sum(len(c.lengths) for _, c in batch) >= self.config.batch_max_windows:
                return

    def _mark_passed(self, batch: list[tuple[_Job, _Chunk]]) -> None:
        """Flag the started requests the pass leaves out: they go first next time (a stream of
        new requests can overtake a big one by one pass at most)."""
        chosen = {id(j) for j, _ in batch}
        for job in self._jobs:
            job.passed = job.started and id(job) not in chosen

    def _full(self, batch: list[tuple[_Job, _Chunk]]) -> bool:
        """No more windows fit: ``batch_max_windows``, or one more of the longest length would
        exceed ``batch_max_samples`` (a chunk of long windows does not wait for more)."""
        n = self._windows(batch)
        longest = max((max(c.lengths) for _, c in batch if c.lengths), default=0)
        return (
            n >= self.config.batch_max_windows or (n + 1) * longest > self.config.batch_max_samples
        )

    def _arrived_locked(self, windows: int) -> None:
        """An arrival of ``windows`` windows: it matches the oldest answered windows."""
        while windows > 0 and self._expected:
            entry = self._expected[0]
            used = min(windows, entry[1])
            entry[1] -= used
            windows -= used
            self._expected_windows -= used
            if entry[1] == 0:
                self._expected.popleft()

    def _answered_locked(self, windows: int, now: float) -> None:
        self._expecting_locked(now)  # forget the old ones: the deque stays short
        if windows > 0:
            self._expected.append([now, windows])
            self._expected_windows += windows

    def _expecting_locked(self, now: float) -> bool:
        """Answered windows whose next request may still come: answered within the horizon
        (``_HORIZON_WAITS`` waits) and not yet matched by an arrival."""
        horizon = now - _HORIZON_WAITS * self.config.batch_max_wait_s
        while self._expected and self._expected[0][0] < horizon:
            self._expected_windows -= self._expected.popleft()[1]
        return self._expected_windows > 0

    def _full_queue_locked(self) -> bool:
        """The queued windows fill a pass (the waiting worker should take them now)."""
        n = 0
        for job in self._jobs:
            n += len(job.chunks[0].lengths) if job.chunks else 0
            if n >= self.config.batch_max_windows:
                return True
        return False

    def _next_batch(self) -> list[tuple[_Job, _Chunk]] | None:
        with self._cond:
            batch: list[tuple[_Job, _Chunk]] = []
            while not batch:
                while not self._jobs:
                    if self._closed:
                        return None
                    if not self._cond.wait(timeout=_IDLE_S) and not self._jobs:
                        self._retired = True
                        return None
                self._take_locked(batch)
                if not batch:  # only requests past their deadline: let their threads act
                    self._cond.wait(timeout=0.001)
            # the wait counts from the moment the worker was free for this batch: the end of
            # the latest pass, or the first arrival when it had been idle
            first = min(j.submitted for j, _ in batch)
            free = self._free_since
            start = first if free is None else max(first, free)
            until = start + self.config.batch_max_wait_s
            # wait for more only while requests arrive faster than the wait apart (adaptive)
            # and requests answered by the latest passes have not come back yet (a closed
            # loop of clients sends its next requests once answered)
            while not self._full(batch) and self._fast_arrivals():
                now = time.perf_counter()
                if now >= until or not self._expecting_locked(now):
                    break
                self._waiting = True
                try:
                    self._cond.wait(timeout=until - now)
                finally:
                    self._waiting = False
                self._take_locked(batch)
            self._mark_passed(batch)
            return batch

    @staticmethod
    def _windows(batch: list[tuple[_Job, _Chunk]]) -> int:
        return sum(len(c.lengths) for _, c in batch)

    def _fast_arrivals(self) -> bool:
        """Requests arrive faster than ``batch_max_wait_s`` apart (the exponentially weighted
        mean gap between arrivals is shorter)."""
        return self._gap < self.config.batch_max_wait_s

    def _loop(self) -> None:
        try:
            while True:
                batch = self._next_batch()
                if batch is None:
                    return
                self._execute(batch)
        finally:
            if self._on_exit is not None:
                self._on_exit(self)

    def _execute(self, batch: list[tuple[_Job, _Chunk]]) -> None:
        material = batch[0][0].material
        t0 = time.perf_counter()
        try:
            windows = _completed([w for _, c in batch for w in c.windows])
            predictions = self.model.predict(windows, material)
            derived = _derived(batch, windows)
        except Exception as exc:
            if len(batch) > 1:  # isolate the guilty request: bisect, the halves alone
                half = len(batch) // 2
                self._execute(batch[:half])
                self._execute(batch[half:])
                return
            job, chunk = batch[0]
            with self._cond:
                if not job.done:
                    self._answered_locked(job.n_windows, time.perf_counter())
                self._finish_locked(job, _shifted(exc, chunk.offset))
                self._free_since = time.perf_counter()
            self._wake_settled()
            return
        elapsed = time.perf_counter() - t0
        samples = sum(c.samples for _, c in batch)
        if self.metrics is not None:
            self.metrics.batch_windows.observe(len(windows))
        answered = 0
        with self._cond:
            self.forwards += 1
            rate = samples / max(elapsed, 1e-6)
            self._throughput = (
                rate if self._throughput == 0 else 0.8 * self._throughput + 0.2 * rate
            )
            at = 0
            for job, chunk in batch:
                n = len(chunk.windows)
                if not job.done and job.pending == 1:
                    answered += job.n_windows
                if not job.done:
                    job.results[chunk.offset : chunk.offset + n] = predictions[at : at + n]
                    job.inputs[chunk.offset : chunk.offset + n] = windows[at : at + n]
                    job.derived[chunk.offset : chunk.offset + n] = derived[at : at + n]
                    job.pending -= 1
                    if job.pending == 0:
                        job.done = True
                        job.future.set_result(
                            Executed(
                                inputs=[w for w in job.inputs if w is not None],
                                predictions=[p for p in job.results if p is not None],
                                derived=job.derived if job.derive is not None else None,
                            )
                        )
                        if job.waiter is not None:
                            self._settled.append(job)
                at += n
            self._free_since = now = time.perf_counter()
            self._answered_locked(answered, now)
        self._wake_settled()


class Executor:
    """The execution queues of one application: one :class:`ModelQueue` per loaded version."""

    def __init__(self, config: ExecutionConfig, metrics: Metrics | None = None) -> None:
        self.config = config
        self.metrics = metrics
        self._queues: dict[int, ModelQueue] = {}
        self._lock = threading.Lock()
        self._life = LifespanCount()

    def queue(self, model: LoadedModel) -> ModelQueue:
        """The queue of ``model``, started on first use."""
        with self._lock:
            if self._life.closed:
                raise ServiceUnavailable("the service is shutting down")
            q = self._queues.get(id(model))
            if q is None or q.model is not model or not q.alive:
                q = ModelQueue(model, self.config, self.metrics, on_exit=self._forget)
                self._queues[id(model)] = q
            return q

    def _forget(self, q: ModelQueue) -> None:
        with self._lock:
            if self._queues.get(id(q.model)) is q:
                del self._queues[id(q.model)]

    def run(
        self,
        model: LoadedModel,
        windows: Sequence[WindowInput],
        material: Any = None,
        *,
        started: float | None = None,
    ) -> list[WindowPrediction]:
        """Predict ``windows`` with ``model`` through its queue; blocks the calling thread
        (:meth:`run_completing`, the predictions only)."""
        return self.run_completing(model, windows, material, started=started).predictions

    def run_completing(
        self,
        model: LoadedModel,
        windows: Sequence[WindowInput],
        material: Any = None,
        *,
        started: float | None = None,
        derive: Derive | None = None,
    ) -> Executed:
        """Predict ``windows`` with ``model`` through its queue; blocks the calling thread.
        Returns the windows as predicted (the derivatives they lacked completed, in the
        worker, over all windows of the pass), their predictions and ``derive`` of them
        (:data:`Derive`; computed in the worker too), if given.

        Args:
            model: the loaded version.
            windows: the request's windows (validated).
            material: the request's material override, or None.
            started: ``time.perf_counter()`` at the request's start (the deadline counts from
                it); default now.

        Raises:
            Overloaded: the queue is full (429).
            DeadlineExceeded: not done within ``deadline_s`` of ``started`` (503).
            InputError, ValueError: the model refused a window (indices of this request).
        """
        q, job, deadline = self._submit(model, windows, material, started, derive)
        try:
            return job.future.result(timeout=max(0.0, deadline - time.perf_counter()))
        except TimeoutError:
            return self._past_deadline(q, job)

    async def run_async(
        self,
        model: LoadedModel,
        windows: Sequence[WindowInput],
        material: Any = None,
        *,
        started: float | None = None,
        derive: Derive | None = None,
        settle: Settle | None = None,
        context: Any = None,
    ) -> Executed:
        """:meth:`run_completing` for a coroutine: the request waits on the event loop
        instead of blocking a thread; the same queue, admission and deadline. The worker
        wakes the coroutines of a pass together, with one ``loop.call_soon_threadsafe`` per
        pass (not one per request, as ``asyncio.wrap_future`` would); the deadline is a timer
        on the loop. ``settle``: what to make of the result, once for every request of the
        pass that gives it (:data:`Settle`, called with ``context``), before they are woken:
        ``Executed.settled`` (None when it was not settled: a request that was not predicted
        in a pass, or a ``settle`` that failed)."""
        loop = asyncio.get_running_loop()
        waiter: asyncio.Future[None] = loop.create_future()
        q, job, deadline = self._submit(
            model,
            windows,
            material,
            started,
            derive,
            (loop, waiter),
            (settle, context) if settle is not None else None,
        )
        if not job.future.done():
            timer = loop.call_at(
                loop.time() + max(0.0, deadline - time.perf_counter()), _expire, waiter
            )
            try:
                await waiter
            finally:
                timer.cancel()
        if job.future.done():
            executed = job.future.result()
            if job.settled is not None:
                return executed._replace(settled=job.settled)
            return executed
        return self._past_deadline(q, job)

    def _submit(
        self,
        model: LoadedModel,
        windows: Sequence[WindowInput],
        material: Any,
        started: float | None,
        derive: Derive | None = None,
        waiter: _Waiter | None = None,
        settle: tuple[Settle, Any] | None = None,
    ) -> tuple[ModelQueue, _Job, float]:
        start = time.perf_counter() if started is None else started
        deadline = start + self.config.deadline_s
        q = self.queue(model)
        for attempt in (1, 2):
            try:
                job = q.submit(
                    windows,
                    material,
                    started=start,
                    deadline=deadline,
                    derive=derive,
                    waiter=waiter,
                    settle=settle,
                )
                break
            except _Retired:  # its worker just ended for idleness: a new one takes it
                if attempt == 2:
                    raise
                q = self.queue(model)
        return q, job, deadline

    def _past_deadline(self, q: ModelQueue, job: _Job) -> Executed:
        """Withdraw ``job`` (its deadline passed) and raise DeadlineExceeded, unless it was done
        meanwhile."""
        q.withdraw(job)
        if job.future.done() and job.future.exception() is None:
            return job.future.result()
        if self.metrics is not None:
            self.metrics.shed_requests.labels(reason="deadline").inc()
        raise DeadlineExceeded(
            f"the prediction was not done within its deadline of {self.config.deadline_s:g} s "
            "(HPINN_PREDICTION_DEADLINE_S): the model is busy; retry later or send fewer "
            "samples",
            retry_after=q.retry_after(),
        ) from None

    def forwards(self) -> int:
        """Forward passes run by the live queues (tests)."""
        with self._lock:
            return sum(q.forwards for q in self._queues.values())

    def open(self) -> None:
        """Enter one run of the application's lifespan. The same app may be started more than
        once, even overlapping (a test client inside another, an ASGI tool that runs its own
        lifespan): the executor stops only when the last of them has closed, and accepts work
        again when one starts after a shutdown (a closed queue is replaced on its next use)."""
        with self._lock:
            self._life.enter()

    def close(self) -> None:
        """Leave one run of the lifespan; the last one stops every worker (shutdown)."""
        with self._lock:
            if not self._life.leave():
                return
            queues = list(self._queues.values())
        for q in queues:
            q.close()
