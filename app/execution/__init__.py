"""The one execution queue of the service's predictions (``/v1`` and ``/v2``).

See :mod:`app.execution.queue`: a queue and a worker thread per loaded model version,
adaptive micro-batching, chunking of big requests, admission control and deadlines.
"""

from app.execution.queue import (
    Derive,
    Executed,
    ExecutionConfig,
    Executor,
    ModelQueue,
    Settle,
    check_request_size,
)

__all__ = [
    "Derive",
    "Executed",
    "ExecutionConfig",
    "Executor",
    "ModelQueue",
    "Settle",
    "check_request_size",
]
