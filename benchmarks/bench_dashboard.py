"""Server time of the dashboard's pages over a large store of predictions.

Seeds ``--runs`` stored runs (default 100,000; one window each, spread over the last
``--days`` days, four model versions, residuals on a third of the windows, drive-limit flags on
some) straight into a fresh database with bulk inserts (adding them to the hourly rollup with
``app.predictions.rollup.record``, as the service's write path does), then stores one real
``--steps``-sample prediction (default 4096) through ``POST /v1/predictions`` with the shipped
checkpoint. It then times, in this process through Starlette's TestClient (the full request:
session check, SQL, template rendering; no network), the median and the worst of ``--repeat``
requests of:

* the overview (``/``) for the last hour, the last day, the last week and all time;
* ``GET /v1/predictions/summary`` over all runs (the SQL aggregation alone);
* the runs list, first page (50 rows) newest first, sorted by latency, and filtered by shovel;
* the run page of the ``--steps``-sample window;
* the model health page (last 30 days; not part of the target).

Target: each page <= 1 s server time. Figures: docs/results.md.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_dashboard.py [--database-url URL]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
import uuid
import warnings
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import insert, select

from app.core.db import make_engine, make_session_factory, session_scope
from app.core.migrate import upgrade
from app.core.settings import Settings
from app.keys.service import create_key
from app.main import create_app
from app.predictions.models import PredictionRun, PredictionWindow

try:
    from app.predictions import rollup
    from app.predictions.storage import encode_arrays
except ImportError:  # the code before the rollup (for before/after runs of this script)
    from app.predictions.service import encode_arrays  # type: ignore[attr-defined,no-redef]

    rollup = None  # type: ignore[assignment]
from app.registry import service as registry
from app.registry.models import ModelVersion
from hpinn.checkpoint import default_checkpoint_path

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient


def _seed(settings: Settings, n_runs: int, days: float, seed: int) -> None:
    engine = make_engine(settings.database_url)
    upgrade(engine)
    factory = make_session_factory(engine)
    checkpoint = Path(default_checkpoint_path())
    with session_scope(factory) as session:
        versions: list[ModelVersion] = []
        for label in ("bench-1", "bench-2", "bench-3", "bench-4"):
            versions.append(
                registry.register_version(
                    session=session,
                    data_dir=settings.data_dir,
                    checkpoint_dir=checkpoint,
                    model_name="bench",
                    version=label,
                    source="upload",
                )
            )
        ids = [(v.id, v.model.name, v.version, v.sha256, v.kind) for v in versions]
    rng = np.random.default_rng(seed)
    blob = encode_arrays(
        {
            k: rng.standard_normal(120)
            for k in ("psi", "r", "depth", "out_hoist_force", "out_crowd_force")
        }
    )
    now = datetime.now(UTC)
    chunk = 10_000
    for start in range(0, n_runs, chunk):
        size = min(chunk, n_runs - start)
        ages = rng.uniform(0, days * 86400, size)
        latency = rng.gamma(2.0, 4.0, size)
        which = rng.integers(0, len(ids), size)
        measured = rng.random(size) < 1 / 3
        over = rng.random(size) < 0.05
        runs, windows = [], []
        for i in range(size):
            vid, name, label, sha, kind = ids[int(which[i])]
            run_id = str(uuid.uuid4())
            runs.append(
                dict(
                    id=run_id,
                    created_at=now - timedelta(seconds=float(ages[i])),
                    endpoint="single",
                    model_version_id=vid,
                    model_name=name,
                    model_version=label,
                    model_sha256=sha,
                    model_kind=kind,
                    latency_ms=float(latency[i]),
                    model_ms=float(latency[i]) * 0.6,
                    n_windows=1,
                    n_steps=120,
                    limit_exceeded=bool(over[i]),
                )
            )
            hoist = float(rng.gamma(4.0, 2e4)) if measured[i] else None
            crowd = float(rng.gamma(4.0, 8e3)) if measured[i] else None
            windows.append(
                dict(
                    run_id=run_id,
                    position=0,
                    shovel_id=f"shovel-{int(rng.integers(1, 21))}",
                    cycle_id=f"cycle-{start + i}",
                    n_steps=120,
                    dt=0.1,
                    arrays=blob,
                    hoist_rmse=hoist,
                    hoist_mae=hoist,
                    hoist_r2=0.9 if measured[i] else None,
                    crowd_rmse=crowd,
                    crowd_mae=crowd,
                    crowd_r2=0.95 if measured[i] else None,
                    limit_exceeded=bool(over[i]),
                )
            )
        with session_scope(factory) as session:
            session.execute(insert(PredictionRun), runs)
            session.execute(insert(PredictionWindow), windows)
            if rollup is not None:  # the hourly rollup, as the service maintains it
                rollup.record(session, runs, windows)
    engine.dispose()


def _time(client: TestClient, path: str, repeat: int) -> tuple[float, float, int]:
    times = []
    status = 0
    for _ in range(repeat):
        t0 = time.perf_counter()
        resp = client.get(path)
        times.append(time.perf_counter() - t0)
        status = resp.status_code
    return statistics.median(times), max(times), status


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100_000)
    parser.add_argument("--days", type=float, default=30.0)
    parser.add_argument("--steps", type=int, default=4096)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--database-url", default="", help="default: a temporary SQLite file")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(
            data_dir=Path(tmp),
            database_url=args.database_url,
            job_executor="worker",
            torch_threads=1,
            _env_file=None,  # type: ignore[call-arg]
        )
        t0 = time.perf_counter()
        _seed(settings, args.runs, args.days, args.seed)
        seeded = time.perf_counter() - t0
        with TestClient(create_app(settings), follow_redirects=False) as client:
            engine = make_engine(settings.database_url)
            with session_scope(make_session_factory(engine)) as session:
                key = create_key(session=session, scope="predict", name="bench").plaintext
                total = session.scalar(select(PredictionRun.id).limit(1))
            engine.dispose()
            assert total is not None
            s = np.linspace(0, 1, args.steps)
            body = {
                "psi": (0.25 + 0.55 * s).tolist(),
                "r": (9.4 + 2.2 * s - 0.6 * s**2).tolist(),
                "depth": np.clip(1.8 * np.sin(np.pi * s), 0, None).tolist(),
                "dt": 12.0 / args.steps,
            }
            headers = {"Authorization": f"Bearer {key}"}
            run = client.post("/v1/predictions", json=body, headers=headers)
            run.raise_for_status()
            run_id = run.json()["id"]
            page = client.get("/").text
            token = page.split('name="csrf_token" value="')[1].split('"')[0]
            signed = client.post("/signin", data={"api_key": key, "csrf_token": token})
            assert signed.status_code == 303, signed.text
            cases: list[tuple[str, str, Any]] = [
                ("overview, last hour", "/?range=hour", None),
                ("overview, last day", "/?range=day", None),
                ("overview, last week", "/?range=week", None),
                ("overview, all time", "/?range=all", None),
                ("GET /v1/predictions/summary, all", "/v1/predictions/summary", headers),
                ("runs list, newest first", "/dashboard/runs", None),
                ("runs list, by latency", "/dashboard/runs?sort=latency_ms", None),
                ("runs list, one shovel", "/dashboard/runs?shovel_id=shovel-7", None),
                (f"run page, {args.steps}-step window", f"/dashboard/runs/{run_id}", None),
                ("model health, last 30 days", "/dashboard/health", None),
            ]
            backend = "PostgreSQL" if settings.database_url.startswith("postgresql") else "SQLite"
            print(
                f"dashboard server time: {args.runs:,} runs over {args.days:g} days on {backend}; "
                f"seeded in {seeded:.1f} s; {platform.processor() or platform.machine()}, "
                f"median (worst) of {args.repeat} requests; load average "
                + " ".join(f"{x:.1f}" for x in os.getloadavg())
            )
            print(f"{'page':42s} {'median s':>9s} {'worst s':>9s}  status  <= 1 s")
            for label, path, extra in cases:
                if extra is not None:
                    times = []
                    for _ in range(args.repeat):
                        t0 = time.perf_counter()
                        client.get(path, headers=extra).raise_for_status()
                        times.append(time.perf_counter() - t0)
                    med, worst, status = statistics.median(times), max(times), 200
                else:
                    med, worst, status = _time(client, path, args.repeat)
                ok = "yes" if med <= 1.0 else "NO"
                print(f"{label:42s} {med:9.3f} {worst:9.3f}  {status:6d}  {ok}")


if __name__ == "__main__":
    main()
