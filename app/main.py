"""The FastAPI application factory.

``create_app(settings)`` builds everything but connects to nothing; the lifespan (run by
uvicorn or by ``TestClient`` as a context manager) then, in order:

1. migrates the database to the newest Alembic revision (the only source of the schema);
2. when authentication is on and no API key exists yet, creates a first admin key
   (``HPINN_BOOTSTRAP_ADMIN_KEY`` or a random one) and prints it once;
3. registers the default checkpoint (``HPINN_DEFAULT_CHECKPOINT``, by default the shipped model)
   unless a version with the same weights is registered, and points the default alias
   (production) at it when the model has no such alias yet, or when the alias still points at
   an earlier default checkpoint placed there by a start-up (a new package's model takes over);
   an alias moved through the API is never overridden;
4. loads and warms the default model (``/readyz`` turns ready);
5. with ``HPINN_JOB_EXECUTOR=local``, recovers jobs interrupted by a previous stop and starts
   the in-process job runtime (stopped again at shutdown).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.types import Receive, Scope, Send

import hpinn
from app.artifacts.store import configure as configure_artifacts
from app.artifacts.store import version_fetcher
from app.core.db import (
    WalCheckpointer,
    check_connection,
    make_engine,
    make_session_factory,
    private_dir,
    session_scope,
)
from app.core.docs import install_docs
from app.core.errors import (
    Conflict,
    NotFound,
    ServiceError,
    document_problem_responses,
    install_error_handlers,
)
from app.core.heap import BodyPause, settle_heap
from app.core.http import InputGuardMiddleware, SecurityHeadersMiddleware
from app.core.limits import BodyLimitMiddleware
from app.core.metrics import MetricsMiddleware, make_metrics
from app.core.migrate import upgrade
from app.core.serving import ServingCache
from app.core.settings import Settings
from app.core.startup_lock import startup_lock
from app.core.state import AppState
from app.dashboard import install as install_dashboard
from app.execution import ExecutionConfig, Executor
from app.jobs.engine import configure as configure_task_engine
from app.keys.service import count_keys, create_key
from app.predictions import fast
from app.predictions.writer import RunWriter
from app.registry import service as registry
from app.registry.models import AliasEvent, ModelAlias, ModelVersion
from app.registry.runtime import ModelCache
from hpinn.checkpoint import CheckpointError, default_checkpoint_path, read_manifest
from hpinn.runtime import keep_freed_memory

__all__ = ["UPLOAD_PATHS", "ServiceApp", "create_app", "create_app_from_environment"]

_log = logging.getLogger("hpinn.service")

UPLOAD_PATHS = ("/v1/models", "/v1/datasets")
"""POST targets that may receive ``max_upload_bytes`` instead of ``max_body_bytes``."""


def _bootstrap_key(state: AppState) -> None:
    settings = state.settings
    if not settings.auth_enabled:
        return
    with session_scope(state.session_factory) as session:
        if count_keys(session=session) > 0:
            return
        supplied = settings.bootstrap_admin_key
        created = create_key(
            session=session,
            scope="admin",
            name="bootstrap admin",
            plaintext=supplied.get_secret_value() if supplied is not None else None,
        )
    if supplied is None:
        message = (
            "\n" + "=" * 72 + "\nFirst start: created an admin API key (shown only once):\n\n"
            f"    {created.plaintext}\n\nSend it as 'Authorization: Bearer <key>'. Create more "
            "with `hpinn keys create`.\n" + "=" * 72
        )
        print(message, flush=True)
        _log.warning("created the first admin API key (id %d); it was printed once", created.key.id)
    else:
        _log.warning("created the first admin API key from HPINN_BOOTSTRAP_ADMIN_KEY")


def _register_default(state: AppState, checkpoint: Path) -> str:
    """Register the default checkpoint (idempotent) and return its model name."""
    settings = state.settings
    try:
        manifest = read_manifest(checkpoint)
    except CheckpointError as exc:
        raise RuntimeError(f"HPINN_DEFAULT_CHECKPOINT={checkpoint}: {exc}") from exc
    name = manifest.name
    with session_scope(state.session_factory) as session:
        existing = registry.find_version_by_sha(
            session=session, name=name, sha256=manifest.weights_sha256
        )
        if existing is None:
            label = manifest.version
            taken = {v.version for v in _versions_or_empty(session, name)}
            if label in taken:
                label = f"{label}-{manifest.weights_sha256[:8]}"
            existing = registry.register_version(
                session=session,
                data_dir=settings.data_dir,
                checkpoint_dir=checkpoint,
                version=label,
                source="default",
            )
            _log.info("registered the default checkpoint as %s:%s", name, label)
        model = registry.get_model(session=session, name=name)
        current = next((a for a in model.aliases if a.alias == settings.default_alias), None)
        if current is None or (
            current.version_id != existing.id and _set_by_start_up(session, current)
        ):
            if current is not None:
                _log.warning(
                    "the default checkpoint changed: moving %s:%s from version %s to %s",
                    name,
                    settings.default_alias,
                    current.version.version,
                    existing.version,
                )
            registry.move_alias(
                session=session, name=name, alias=settings.default_alias, version=existing.version
            )
    return name


def _set_by_start_up(session: Session, alias: ModelAlias) -> bool:
    """True when ``alias`` points at a version registered from a default checkpoint and its
    last move was made by a start-up (no API key), so a new default checkpoint (an upgraded
    package) may take it over; an alias someone moved through the API is left alone."""
    if alias.version.source != "default":
        return False
    last = session.scalars(
        select(AliasEvent)
        .where(AliasEvent.model_id == alias.model_id, AliasEvent.alias == alias.alias)
        .order_by(AliasEvent.id.desc())
    ).first()
    return last is None or last.key_id is None


def _versions_or_empty(session: Session, name: str) -> list[ModelVersion]:
    try:
        return list(registry.list_versions(session=session, name=name))
    except NotFound:
        return []


def _no_default_model_reason(settings: Settings) -> str:
    """Why there is no default model, and how to get one (readiness error and start-up log)."""
    fixes = (
        "set HPINN_DEFAULT_CHECKPOINT to a checkpoint directory, or upload one (POST /v1/models "
        "with aliases=production) and set HPINN_DEFAULT_MODEL_NAME to its name"
    )
    if "default_checkpoint" in settings.model_fields_set:
        return f"no default model: HPINN_DEFAULT_CHECKPOINT is empty; {fixes}"
    shipped = Path(default_checkpoint_path())
    # the unauthenticated /readyz names the checkpoint, not the server's absolute path (logged)
    _log.info("the shipped checkpoint would be at %s", shipped)
    return (
        f"no default model: the shipped checkpoint hpinn/checkpoints/{shipped.name} is not "
        f"present (this installation carries no trained model); {fixes}"
    )


def _warm_default(state: AppState) -> None:
    name = state.default_model_name
    if name is None:
        reason = _no_default_model_reason(state.settings)
        state.startup_errors.append(reason)
        _log.warning("NOT READY: %s", reason)
        return
    with session_scope(state.session_factory) as session:
        try:
            version = registry.resolve_version(
                session=session,
                selection=registry.ModelSelection(name=name, alias=state.settings.default_alias),
            )
        except NotFound as exc:
            state.startup_errors.append(exc.detail)
            _log.warning("NOT READY: %s", exc.detail)
            return
        try:
            loaded = state.model_cache.for_version(version, state.settings.data_dir)
            loaded.warm()
        except ServiceError as exc:
            state.startup_errors.append(exc.detail)
            _log.warning("NOT READY: %s", exc.detail)


def _start_jobs(state: AppState) -> None:
    if state.settings.job_executor != "local":
        return
    from app.jobs.queue import recover_interrupted_jobs
    from app.jobs.runtime import JobRuntime

    report = recover_interrupted_jobs(state.session_factory)
    _log.info("job recovery at start-up: %s", report)
    runtime = JobRuntime(state.settings, state.session_factory, metrics=state.metrics)
    runtime.start()
    state.job_runtime = runtime


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    state: AppState = app.state.hpinn
    settings = state.settings
    logging.getLogger("hpinn").setLevel(settings.log_level.upper())
    if not settings.auth_enabled:
        _log.warning(
            "AUTHENTICATION IS DISABLED (HPINN_AUTH_ENABLED=false): every caller is an admin"
        )
    if settings.env == "production" and settings.is_sqlite:
        _log.warning("production with SQLite: fine for one node; use PostgreSQL to scale out")
    private_dir(settings.data_dir)
    check_connection(state.engine)
    with startup_lock(state.engine):  # replicas starting together: one after the other
        upgrade(state.engine)
        _bootstrap_key(state)
        if settings.default_checkpoint is not None:
            try:
                name = _register_default(state, settings.default_checkpoint)
            except Conflict:  # a concurrent start-up (SQLite, --workers N) registered it
                name = _register_default(state, settings.default_checkpoint)
            state.default_model_name = settings.default_model_name or name
        else:
            state.default_model_name = settings.default_model_name
    _warm_default(state)
    settle_heap()  # the start-up's objects out of the garbage collector's way (once)
    state.executor.open()  # one lifespan more (the same app may be started again)
    if state.checkpointer is not None:
        state.checkpointer.start()
    if state.run_writer is not None:
        state.run_writer.open()
    state.ready = not state.startup_errors
    _start_jobs(state)
    try:
        yield
    finally:
        if state.job_runtime is not None:
            state.job_runtime.stop()
        state.executor.close()
        if state.run_writer is not None:
            state.run_writer.close()  # writes the runs still queued
        if state.checkpointer is not None:
            state.checkpointer.close()  # a last checkpoint
        state.engine.dispose()


class ServiceApp(FastAPI):
    """The FastAPI application with the hot prediction routes served in front of its stack
    (:mod:`app.predictions.fast`: a valid JSON ``POST /v1/predictions`` or ``:batch`` without
    an idempotency key); everything else, and whatever that path leaves, is the FastAPI app's."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (
            scope["type"] == "http"
            and scope["method"] == "POST"
            and scope["path"] in fast.PATHS
            and not self.root_path
        ):
            with BodyPause(scope) as pause:  # a big batch: no collections while computed
                await fast.serve(
                    self, scope, pause.receive(receive), pause.send(send), super().__call__
                )
            return
        await super().__call__(scope, receive, send)


def create_app(settings: Settings, *, model_cache: ModelCache | None = None) -> FastAPI:
    """Build the application for ``settings`` (nothing connects until the lifespan runs).

    Args:
        settings: the service settings.
        model_cache: share an existing cache of loaded models (tests start several apps);
            default: a new cache of ``settings.model_cache_size`` entries.
    """
    from app.datasets.router import router as datasets_router
    from app.health import router as health_router
    from app.jobs.router import router as jobs_router
    from app.keys.router import router as keys_router
    from app.predictions.router import router as predictions_router
    from app.registry.router import router as registry_router
    from app.trajectories.router import router as trajectories_router
    from app.v2.router import router as v2_router

    engine = make_engine(
        settings.database_url,
        connect_timeout=settings.database_connect_timeout_s,
        background_checkpoints=settings.is_sqlite,  # WalCheckpointer below
    )
    metrics = make_metrics()
    if settings.keep_freed_memory:
        keep_freed_memory()  # process-wide, changes no value (hpinn.runtime)
    execution = ExecutionConfig(
        batch_max_windows=settings.batch_max_windows,
        batch_max_samples=settings.batch_max_samples,
        batch_max_wait_s=settings.batch_max_wait_ms / 1e3,
        queue_max_samples=settings.queue_max_samples,
        deadline_s=settings.prediction_deadline_s,
    )
    state = AppState(
        settings=settings,
        engine=engine,
        session_factory=make_session_factory(engine),
        metrics=metrics,
        model_cache=model_cache
        if model_cache is not None  # an empty cache is falsy (len 0): test for None
        else ModelCache(capacity=settings.model_cache_size, threads=settings.torch_threads),
        executor=Executor(execution, metrics),
    )
    if settings.is_sqlite:
        state.checkpointer = WalCheckpointer(engine)
    state.run_writer = RunWriter(
        engine,
        metrics,
        after_commit=state.checkpointer.poke if state.checkpointer is not None else None,
    )
    state.serving = ServingCache(engine)
    configure_task_engine(state.session_factory, settings)  # submit_job defers procrastinate's
    if configure_artifacts(state.session_factory, settings.artifacts_url) == "db":
        state.model_cache.add_fetcher(
            settings.data_dir, version_fetcher(state.session_factory, settings.data_dir)
        )
    app = ServiceApp(
        title="hpinn",
        version=hpinn.__version__,
        summary="Physics-informed load prediction for electric cable shovels",
        lifespan=_lifespan,
        docs_url=None,  # served below from the installed swagger-ui-bundle, no CDN
        redoc_url=None,
    )
    app.state.hpinn = state
    install_error_handlers(app)  # innermost: the catch-all 500 keeps the connection
    app.add_middleware(
        BodyLimitMiddleware,
        max_body_bytes=settings.max_body_bytes,
        max_upload_bytes=settings.max_upload_bytes,
        upload_paths=UPLOAD_PATHS,
    )
    app.add_middleware(InputGuardMiddleware, upload_paths=UPLOAD_PATHS)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.add_middleware(SecurityHeadersMiddleware)
    install_docs(app)
    for router in (
        health_router,
        predictions_router,
        registry_router,
        keys_router,
        datasets_router,
        jobs_router,
        trajectories_router,
        v2_router,
    ):
        app.include_router(router)
    install_dashboard(app)
    document_problem_responses(app)
    return app


def create_app_from_environment() -> FastAPI:
    """The application for the ``HPINN_*`` environment: the factory each worker process of
    ``hpinn serve --workers N`` imports (uvicorn's ``factory=True``)."""
    from app.core.settings import get_settings

    return create_app(get_settings())
