"""What one application instance holds: settings, engine, sessions, metrics, models, jobs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.core.metrics import Metrics
from app.core.settings import Settings

if TYPE_CHECKING:
    from app.execution import Executor
    from app.predictions.writer import RunWriter
    from app.registry.runtime import ModelCache

__all__ = ["AppState"]


@dataclass
class AppState:
    """Per-app resources, stored on ``app.state.hpinn`` by :func:`app.main.create_app`."""

    settings: Settings
    engine: Engine
    session_factory: sessionmaker[Session]
    metrics: Metrics
    model_cache: ModelCache
    executor: Executor
    run_writer: RunWriter | None = None
    """Group commits of prediction runs (``app.predictions.writer``); None: each request
    commits its own run."""
    checkpointer: Any | None = None
    """The WAL checkpoints of a SQLite database (:class:`app.core.db.WalCheckpointer`), run
    in a thread of their own instead of inside a request's commit; None on PostgreSQL."""
    serving: Any | None = None
    """The request-path caches of API keys and model selections
    (:class:`app.predictions.serving.ServingCache`)."""
    default_model_name: str | None = None
    job_runtime: Any | None = None
    ready: bool = False
    startup_errors: list[str] = field(default_factory=list)
    hot_means: tuple[tuple[Any, ...], Any] | None = field(default=None, repr=False, compare=False)
    """What the hot prediction path lends its requests (``ServiceMeans``) with what it was
    made of, built once (``app.predictions.fast``)."""
