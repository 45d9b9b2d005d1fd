"""What a 1024-window batch costs the service besides the model, in CPU time (docs/results.md,
"Eighth round: batches").

The app of ``--app-root`` (default: this checkout) runs in this process, as in
``bench_api.py``'s asgi transport; each ``POST /v1/predictions:batch`` (JSON, then the Arrow
form) is timed by the CPU time of every thread of the process (``/proc/self/task``: user +
system, in clock ticks) over the request, split into the model's worker thread
(``hpinn-model-*``: the forward pass, the derivatives and hoist speeds it completes) and all
the others (the event loop's parse, the route's checks, results, rendering, the writer's
insert and commit, the WAL checkpoints): CPU time moves less with the machine's other load
than wall time. Printed per form: the median over ``--repeats`` requests (one warm-up first)
of the non-model CPU, the model thread's CPU, and the in-request ratio of ``bench_api.py``.

    OMP_NUM_THREADS=1 taskset -c 1 python benchmarks/bench_batch_cpu.py [--app-root DIR]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import warnings
from pathlib import Path


def _thread_cpu_ms() -> dict[str, tuple[str, float]]:
    """Per thread id of this process: its Python thread name and its CPU time so far (ms)."""
    names = {str(t.native_id): t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, tuple[str, float]] = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except FileNotFoundError:  # the thread ended
            continue
        out[tid] = (names.get(tid, "?"), (int(fields[11]) + int(fields[12])) / tick * 1e3)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--app-root", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--windows", type=int, default=1024)
    args = parser.parse_args()
    root = args.app_root.resolve()
    sys.path.insert(0, str(root))
    from app.core.settings import Settings
    from app.main import create_app
    from benchmarks.bench_api import (
        BOOTSTRAP_KEY,
        Case,
        _asgi_post,
        _checkpoint,
        _cycles,
        _headers,
        _payload,
        _reported,
        _settings_env,
    )

    with warnings.catch_warnings():  # starlette's TestClient would prefer httpx2
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    work = Path(tempfile.mkdtemp(prefix="bench-batch-cpu"))
    checkpoint, _ = _checkpoint(None, work)
    env = _settings_env(work / "data", checkpoint)
    fields = {k.removeprefix("HPINN_").lower(): v for k, v in env.items()}
    settings = Settings.model_validate(fields)
    bodies = _cycles(120, args.windows)
    app = create_app(settings)
    load = os.getloadavg()[0]
    with warnings.catch_warnings(), TestClient(app) as client:
        warnings.simplefilter("ignore")
        post = _asgi_post(app, client.portal, {"Authorization": f"Bearer {BOOTSTRAP_KEY}"})
        for arrow in (False, True):
            case = Case("batch", "/v1/predictions:batch", args.windows, args.repeats, arrow)
            payload = _payload(case, bodies)
            other, model, ratio = [], [], []
            for i in range(args.repeats + 1):
                before = _thread_cpu_ms()
                reply = post(case.path, payload, _headers(case))
                after = _thread_cpu_ms()
                if reply.status_code != 200:
                    raise SystemExit(f"HTTP {reply.status_code}: {reply.content[:300]!r}")
                if i == 0:
                    continue  # warm-up
                spent = {t: (n, ms - before.get(t, (n, 0.0))[1]) for t, (n, ms) in after.items()}
                in_model = sum(ms for n, ms in spent.values() if n.startswith("hpinn-model"))
                other.append(sum(ms for _, ms in spent.values()) - in_model)
                model.append(in_model)
                ratio.append(reply.seconds / (float(_reported(reply)["model_ms"]) / 1e3))
            print(
                f"{root} {args.windows} {'arrow' if arrow else 'json'}: non-model CPU ms "
                f"p50 {statistics.median(other):.0f} {sorted(round(x) for x in other)}, model "
                f"thread CPU ms p50 {statistics.median(model):.0f}, in request "
                f"{statistics.median(ratio):.3f} (1-min load {load:.2f})",
                flush=True,
            )


if __name__ == "__main__":
    main()
