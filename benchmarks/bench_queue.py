"""Head-of-line blocking: single windows while one big batch runs, without and with the queue.

One thread predicts a batch of ``--windows`` × ``--steps`` samples (default 64 × 4096, the
largest request ``HPINN_MAX_REQUEST_SAMPLES`` admits); meanwhile another sends one 120-sample
window after another and records each one's latency. "Direct" is the service before the
execution queue (one lock per model: a window waits for the whole batch); "queue" is
``app.execution.Executor`` with the default settings (the batch split into chunks of
``HPINN_BATCH_MAX_SAMPLES``, served round robin). Prints the batch's wall time and the single
windows' p50/max latency for each.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_queue.py [--windows 64 --steps 4096]
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import numpy as np
import torch

from app.core.settings import Settings
from app.execution import ExecutionConfig, Executor
from app.registry.runtime import LoadedModel
from hpinn.checkpoint import default_checkpoint_path
from hpinn.inference import Predictor, WindowInput


def _window(steps: int, seed: int) -> WindowInput:
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 1.0, steps)
    return WindowInput(
        psi=0.3 + 0.5 * s + 0.01 * rng.standard_normal(steps),
        r=9.5 + 2.0 * s,
        depth=np.maximum(0.0, np.sin(np.pi * s)) * 2.0,
        dt=0.1,
    )


def _run(big: list[WindowInput], call: object) -> tuple[float, list[float]]:
    assert callable(call)
    single = [_window(120, 1)]
    latencies: list[float] = []
    done = threading.Event()

    def batch() -> None:
        call(big)
        done.set()

    t0 = time.perf_counter()
    worker = threading.Thread(target=batch)
    worker.start()
    time.sleep(0.05)  # the batch is running
    while not done.is_set():
        s0 = time.perf_counter()
        call(single)
        latencies.append(time.perf_counter() - s0)
    worker.join()
    return time.perf_counter() - t0, latencies


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--steps", type=int, default=4096)
    args = parser.parse_args()
    torch.set_num_threads(1)
    path = default_checkpoint_path()
    predictor = Predictor.from_checkpoint(path)
    predictor.warmup()
    model = LoadedModel(sha256="bench", kind=predictor.kind, path=path, predictor=predictor)
    settings = Settings(_env_file=None)  # type: ignore[call-arg]
    config = ExecutionConfig(
        batch_max_windows=settings.batch_max_windows,
        batch_max_samples=settings.batch_max_samples,
        batch_max_wait_s=settings.batch_max_wait_ms / 1e3,
        queue_max_samples=settings.queue_max_samples,
        deadline_s=3600.0,
    )
    executor = Executor(config)
    big = [_window(args.steps, i) for i in range(args.windows)]
    print(f"# {args.windows} x {args.steps} samples beside 120-sample windows, 1 torch thread")
    print("| path | batch wall s | single windows served | single p50 ms | single max ms |")
    print("|---|---:|---:|---:|---:|")
    try:
        for label, call in (("direct (model lock)", model.predict),
                            ("execution queue", lambda w: executor.run(model, w))):  # fmt: skip
            wall, lat = _run(big, call)
            p50 = statistics.median(lat) * 1e3 if lat else float("nan")
            worst = max(lat) * 1e3 if lat else float("nan")
            print(f"| {label} | {wall:.1f} | {len(lat)} | {p50:.1f} | {worst:.1f} |")
    finally:
        executor.close()


if __name__ == "__main__":
    main()
