"""In-process inference latency of a checkpoint (hpinn.inference.Predictor).

Prints p50/p99 wall time of ``Predictor.predict`` for one 120-step window and for a batch of
256 windows (the service's targets: ≤ 5 ms and ≤ 250 ms), float32 on the CPU. The windows are
cut from simulated WK-55 cycles (derivatives given, as the service's clients may send them,
and also without derivatives: they are then computed by central differences).

    .venv/bin/python benchmarks/bench_inference.py [--checkpoint DIR] [--threads N]
        [--steps 120] [--batch 256]

``--steps 4096 --batch 0`` times one long window (the linear-cost target: per sample at most
1.5 × a 120-step window's). ``PYTHONPATH`` picks the code measured (e.g. another checkout).

``--before DIR`` times this checkout and the checkout at DIR side by side: one worker process
per checkout (each imports its own ``hpinn``), asked in turn for ``--block`` calls at a time on
one window (derivatives given; ``--windows N`` and ``--computed`` for a batch or for windows
without derivatives), so that other load on the machine hits both alike; prints both
p50s (wall time, and the calling thread's CPU time, which leaves out the time other processes
held the core) and the largest difference of every output of the two on the benchmark's windows
(absolute, and relative to the output's largest magnitude). ``--dtype float64`` loads the
checkpoint in float64 (the reference for the float32 model's rounding). ``--keep-freed-memory``
calls `hpinn.runtime.keep_freed_memory` in the "after" worker only (with ``--before .``: the
same code with and without the allocator settings).

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_inference.py --threads 1 --batch 0 \
        --before ../main [--repeats 200 --block 10]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from hpinn.checkpoint import default_checkpoint_path
from hpinn.inference import Predictor, WindowInput


def _windows(n: int, steps: int, derivatives: bool) -> list[WindowInput]:
    from hpinn.physics.config import load_material, load_shovel
    from hpinn.simulate.simulator import SimulationConfig, simulate

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        ds = simulate(
            SimulationConfig(shovel=load_shovel("wk55"), material=load_material("ore"),
                             n_cycles=16, seed=7, duration=steps * 0.1 - 0.1)
        ).dataset  # fmt: skip
    cycles = list(ds.cycles())
    out = []
    for i in range(n):
        c = cycles[i % len(cycles)]
        extra = {}
        if derivatives:
            extra = {k: np.asarray(c[k]) for k in ("psi_dot", "r_dot", "psi_ddot", "r_ddot")}
        out.append(
            WindowInput(psi=np.asarray(c["psi"]), r=np.asarray(c["r"]),
                        depth=np.asarray(c["depth"]), dt=c.dt, **extra)
        )  # fmt: skip
    return out


def _time(pred: Predictor, windows: list[WindowInput], repeats: int) -> tuple[float, float]:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pred.predict(windows)
        samples.append(time.perf_counter() - t0)
    samples.sort()
    p99 = samples[min(len(samples) - 1, round(0.99 * (len(samples) - 1)))]
    return statistics.median(samples) * 1e3, p99 * 1e3


def _worker(args: argparse.Namespace) -> None:
    """Serve timing requests on stdin ("N": time N calls; "dump PATH": save the outputs)."""
    pred = _predictor(args)
    one = _windows(args.windows, args.steps, not args.computed)
    for line in sys.stdin:
        command = line.split()
        if command[0] == "dump":
            windows = _windows(8, args.steps, True) + _windows(4, args.steps, False)
            outputs = pred.predict(windows) + [pred.predict([w])[0] for w in windows]
            arrays = {f"{name} {i}": value for i, p in enumerate(outputs)
                      for name, value in vars(p).items() if value is not None}  # fmt: skip
            np.savez(command[1], **arrays)
            print("[]", flush=True)
            continue
        times = []
        for _ in range(int(command[0])):
            t0, c0 = time.perf_counter(), time.thread_time()
            pred.predict(one)
            times.append((time.perf_counter() - t0, time.thread_time() - c0))
        print(json.dumps(times), flush=True)


def _predictor(args: argparse.Namespace) -> Predictor:
    if args.keep_freed_memory:
        from hpinn.runtime import keep_freed_memory

        if not keep_freed_memory():
            raise SystemExit("--keep-freed-memory: this C library takes no mallopt settings")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    if args.dtype == "float64":
        from hpinn.checkpoint import load_checkpoint

        loaded = load_checkpoint(args.checkpoint, dtype=torch.float64)
        pred = Predictor(loaded.model, loaded.manifest, path=loaded.path)
    else:
        pred = Predictor.from_checkpoint(args.checkpoint)
    pred.warmup(steps=args.steps)
    return pred


def _side_by_side(args: argparse.Namespace) -> None:
    """This checkout against ``args.before``, alternating blocks of calls (module docstring)."""
    here = Path(__file__).resolve().parents[1]
    workers = {}
    for name, root in (("before", args.before.resolve()), ("after", here)):
        env = {**os.environ, "PYTHONPATH": str(root)}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", "--steps",
               str(args.steps), "--checkpoint", str(args.checkpoint),
               "--dtype", args.dtype]  # fmt: skip
        if args.threads is not None:
            cmd += ["--threads", str(args.threads)]
        cmd += ["--windows", str(args.windows)] + (["--computed"] if args.computed else [])
        if name == "after" and args.keep_freed_memory:
            cmd.append("--keep-freed-memory")
        workers[name] = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         text=True, env=env, cwd=root)  # fmt: skip

    def ask(name: str, line: str) -> list[list[float]]:
        proc = workers[name]
        assert proc.stdin is not None and proc.stdout is not None
        proc.stdin.write(line + "\n")
        proc.stdin.flush()
        return list(json.loads(proc.stdout.readline()))

    times: dict[str, list[list[float]]] = {"before": [], "after": []}
    for _ in range(max(1, args.repeats // args.block)):
        for name in times:
            times[name] += ask(name, str(args.block))
    with tempfile.TemporaryDirectory() as tmp:
        for name in times:
            ask(name, f"dump {tmp}/{name}.npz")
        old, new = (np.load(f"{tmp}/{name}.npz") for name in ("before", "after"))
        diffs: dict[str, tuple[float, float]] = {}
        for key in old.files:
            output = key.split()[0]
            a, b = old[key], new[key]
            d = float(np.abs(a - b).max())
            r = d / max(float(np.abs(a).max()), 1e-300)
            prev = diffs.get(output, (0.0, 0.0))
            diffs[output] = (max(prev[0], d), max(prev[1], r))
    for proc in workers.values():
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait()
    b50, a50 = (statistics.median(t[0] for t in times[k]) * 1e3 for k in ("before", "after"))
    bc, ac = (statistics.median(t[1] for t in times[k]) * 1e3 for k in ("before", "after"))
    given = "computed" if args.computed else "given"
    print(f"{args.windows} window(s) of {args.steps} steps per call, derivatives {given}, "
          f"{args.dtype}, {len(times['after'])} calls each, alternating blocks of "
          f"{args.block}")  # fmt: skip
    memory = " (keep_freed_memory)" if args.keep_freed_memory else ""
    print(f"  before ({args.before}): p50 {b50:7.2f} ms   after{memory}: p50 {a50:7.2f} ms   "
          f"after/before {a50 / b50:.2f}")  # fmt: skip
    print(f"  thread CPU time p50: before {bc:7.2f} ms   after {ac:7.2f} ms   after/before "
          f"{ac / bc:.2f} (not counting time other processes held the core)")  # fmt: skip
    print("  largest difference after - before over 12 windows (batched and one by one):")
    for output, (d, r) in diffs.items():
        print(f"    {output:>22}: max abs {d:.3g}   max abs / max |before| {r:.3g}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=default_checkpoint_path())
    parser.add_argument("--threads", type=int, default=None, help="torch threads")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--batch", type=int, default=256, help="windows of the batch row (0: none)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                        help="model dtype (float32: the checkpoint's, as served)")  # fmt: skip
    parser.add_argument("--before", type=Path, default=None,
                        help="checkout of the old code: time both side by side")  # fmt: skip
    parser.add_argument("--block", type=int, default=10, help="calls per turn with --before")
    parser.add_argument("--windows", type=int, default=1,
                        help="windows per call with --before (e.g. 32: the batch row)")  # fmt: skip
    parser.add_argument("--computed", action="store_true",
                        help="with --before: windows without derivatives (computed)")  # fmt: skip
    parser.add_argument("--keep-freed-memory", action="store_true",
                        help="call hpinn.runtime.keep_freed_memory (with --before: in the "
                        "'after' worker only)")  # fmt: skip
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker(args)
        return
    if args.before is not None:
        _side_by_side(args)
        return
    pred = _predictor(args)
    print(f"checkpoint {args.checkpoint} ({pred.kind}), torch threads {torch.get_num_threads()}")
    for derivatives in (True, False):
        one = _windows(1, args.steps, derivatives)
        p50_1, p99_1 = _time(pred, one, args.repeats)
        label = "derivatives given" if derivatives else "derivatives computed"
        print(f"{label:>22}: 1 x {args.steps} steps   p50 {p50_1:7.2f} ms  p99 {p99_1:7.2f} ms"
              f"  ({p50_1 / args.steps * 1e3:.1f} µs per sample)")  # fmt: skip
        if args.batch:
            many = _windows(args.batch, args.steps, derivatives)
            p50_b, p99_b = _time(pred, many, max(5, args.repeats // 10))
            print(f"{'':>22}  {args.batch} x {args.steps} steps p50 {p50_b:7.2f} ms  p99 "
                  f"{p99_b:7.2f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
