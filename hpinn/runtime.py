"""Process-wide runtime settings for a process that runs the models: keep freed memory for reuse.

`keep_freed_memory` is public for the service: call it once at start-up in every process that
trains or predicts (the server's workers, a job process; ``hpinn train`` calls it itself,
`hpinn.train.loop`). It changes no computed value.

A training step on CPU allocates and frees the same large buffers every step (the oneDNN LSTM's
forward workspaces, kept for the backward pass, and the gradients: several MB each). glibc's
malloc serves blocks above its mmap threshold (128 KiB, raised adaptively up to 32 MiB) by
``mmap`` and returns freed memory at the top of the heap to the system above its trim threshold,
so each step can fault in fresh zeroed pages for buffers it had a moment ago. With the HPINN's
two LSTMs alive at once in one graph this costs a third of the step: measured (32 cycles of 121
samples, one thread, 23:31-23:35 UTC, load 7-8) forward and backward of the two LSTMs in one
graph 66-70 ms, one after the other 45 ms, in one graph with these settings 40-44 ms; the LSTM
baseline's step 31 ms either way. `keep_freed_memory` sets the mmap threshold to glibc's
maximum (32 MiB) and the trim threshold and top pad high, so freed blocks are reused.

Prediction: a long window or a large batch allocates MB-sized intermediates on every call in
the same way; in process (``benchmarks/bench_inference.py --before . --keep-freed-memory``,
one thread, docs/results.md "Third round: model time", second pass) one 4096-step window took
0.80 × the wall time with the settings (73.7 -> 58.6 ms p50, load 3-5) and a 256-window batch
of 120 steps 0.97 × (395 -> 384 ms); a single 120-step window allocates too little to gain.

The settings are process-wide and stay for the life of the process (its resident memory stays
near its peak instead of shrinking between calls, up to the trim threshold, 1 GiB, of free
memory at the top of the heap); glibc only (elsewhere nothing is changed and the function
returns False).
"""

from __future__ import annotations

import ctypes
import sys

__all__ = ["keep_freed_memory"]

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # glibc's mallopt parameters
MMAP_THRESHOLD = 32 << 20
"""Blocks of at least this size are mmapped (glibc refuses larger values on 64-bit)."""
TRIM_THRESHOLD = 1 << 30
"""Free memory at the top of the heap is returned to the system only above this size."""
TOP_PAD = 64 << 20
"""Extra memory obtained each time the heap grows."""

_applied = False


def keep_freed_memory() -> bool:
    """Set glibc's malloc to keep freed memory for reuse (module docstring); idempotent.

    Returns:
        True when the settings are in place (glibc on Linux), False where the C library has no
        ``mallopt`` or refuses them (e.g. musl, macOS): nothing is changed there.
    """
    global _applied
    if _applied:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)  # the C library the process already uses
        libc.gnu_get_libc_version  # noqa: B018 (glibc only: musl's mallopt ignores everything)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    settings = ((_M_MMAP_THRESHOLD, MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, TRIM_THRESHOLD),
                (_M_TOP_PAD, TOP_PAD))  # fmt: skip
    _applied = all(mallopt(param, value) == 1 for param, value in settings)
    return _applied
