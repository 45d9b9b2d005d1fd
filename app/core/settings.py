"""Service settings, read from ``HPINN_*`` environment variables and an optional ``.env`` file.

Every field is documented in the README's settings table; keep the two in step. Nothing is read
at import time: call :func:`get_settings` (or build :class:`Settings` directly in tests).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings", "get_settings", "shipped_default_checkpoint"]

MiB = 1024 * 1024


def shipped_default_checkpoint() -> Path | None:
    """The checkpoint shipped with the library, or None when the package carries none."""
    from hpinn.checkpoint import default_checkpoint_path

    path = Path(default_checkpoint_path())
    return path if path.is_dir() else None


class Settings(BaseSettings):
    """Configuration of the prediction service (environment prefix ``HPINN_``).

    Rules checked at construction (a ``ValueError`` names the setting and the fix):

    * ``env="production"`` refuses ``auth_enabled=False`` unless
      ``allow_unauthenticated_production=True`` is set as well (two explicit switches).
    * SQLite is accepted in production (a single-node deployment is legitimate) but logged as a
      warning by the application at start-up.
    """

    model_config = SettingsConfigDict(
        env_prefix="HPINN_",
        env_file=".env",
        env_file_encoding="utf-8",
        extra="ignore",
        frozen=True,
    )

    data_dir: Path = Field(
        default=Path("./var"),
        description="Directory of the SQLite file, registered model files and datasets.",
    )
    database_url: str = Field(
        default="",
        description="SQLAlchemy URL; empty means sqlite:///<data_dir>/hpinn.db. "
        "postgresql://... is read as postgresql+psycopg://...",
    )
    env: Literal["development", "production"] = Field(
        default="development", description="Deployment environment; production is stricter."
    )
    auth_enabled: bool = Field(
        default=True, description="Require an API key on /v1 routes (disabling logs a WARNING)."
    )
    allow_unauthenticated_production: bool = Field(
        default=False,
        description="Second switch needed to run production with auth_enabled=false.",
    )
    bootstrap_admin_key: SecretStr | None = Field(
        default=None,
        description="Admin key to create at first start instead of a random one (when no key "
        "exists yet). Without it a random key is generated and printed once.",
    )
    host: str = Field(default="127.0.0.1", description="Interface `hpinn serve` binds to.")
    port: int = Field(default=8000, ge=1, le=65535, description="Port `hpinn serve` binds to.")
    log_level: Literal["debug", "info", "warning", "error", "critical"] = Field(
        default="info", description="Log level of the service and of uvicorn."
    )
    max_window_steps: int = Field(
        default=4096, ge=3, description="Longest window (samples) a prediction accepts."
    )
    max_batch_windows: int = Field(
        default=1024, ge=1, description="Most windows one POST /v1/predictions:batch accepts."
    )
    max_request_samples: int = Field(
        default=262144,
        ge=3,
        description="Most samples (all windows together) one prediction request may carry; "
        "more get 422.",
    )
    batch_max_windows: int = Field(
        default=256,
        ge=1,
        description="Most windows in one forward pass of the execution queue; concurrent "
        "requests are merged up to it, bigger requests split into chunks of it.",
    )
    batch_max_samples: int = Field(
        default=16384,
        ge=3,
        description="Most padded samples (windows x longest window) in one forward pass; a "
        "request's chunks hold at most this many (a lone longer window is its own chunk).",
    )
    batch_max_wait_ms: float = Field(
        default=20.0,
        ge=0,
        description="Longest a forward pass waits for more requests to merge, from the moment "
        "the worker is free for it; it waits only while requests arrive faster than this and "
        "requests the latest passes answered have not come back (a lone client never waits).",
    )
    queue_max_samples: int = Field(
        default=1048576,
        ge=3,
        description="Most samples queued per model version; a request beyond gets 429 with "
        "Retry-After.",
    )
    prediction_deadline_s: float = Field(
        default=30.0,
        gt=0,
        description="A prediction not done this long after the request started gets 503 with "
        "Retry-After.",
    )
    max_body_bytes: int = Field(
        default=32 * MiB,
        ge=1024,
        description="Largest JSON request body (413 above); a batch of 1024 windows of 120 "
        "samples with all nine arrays is about 22 MB.",
    )
    max_upload_bytes: int = Field(
        default=256 * MiB,
        ge=1024,
        description="Largest upload (POST /v1/models, POST /v1/datasets; 413 above).",
    )
    default_checkpoint: Path | None = Field(
        default_factory=shipped_default_checkpoint,
        description="Checkpoint registered at start-up and given the default alias when its "
        "model has none yet, or still has an earlier default placed by a start-up; empty "
        "disables. Default: the shipped model when the package carries it.",
    )
    default_model_name: str | None = Field(
        default=None,
        description="Model used when a request names none; default: the default checkpoint's "
        "model name.",
    )
    default_alias: str = Field(
        default="production", description="Alias used when a request names no version or alias."
    )
    model_cache_size: int = Field(
        default=4, ge=1, description="Loaded model versions kept in memory (LRU)."
    )
    torch_threads: int | None = Field(
        default=None, ge=1, description="torch.set_num_threads for the API process; unset: torch's."
    )
    keep_freed_memory: bool = Field(
        default=True,
        description="glibc: keep freed memory for reuse (hpinn.runtime.keep_freed_memory): "
        "long windows and big batches stop re-faulting their buffers; the resident memory "
        "stays near its peak.",
    )
    job_executor: Literal["local", "worker"] = Field(
        default="local",
        description="local: the API process runs training jobs in spawned processes; worker: "
        "separate `hpinn worker` processes claim them from the database.",
    )
    job_max_concurrency: int = Field(default=1, ge=1, description="Training jobs run at once.")
    job_poll_interval_s: float = Field(
        default=1.0, gt=0, description="Seconds between job-queue polls."
    )
    max_trajectory_candidates: int = Field(
        default=4096, ge=1, description="Most candidates one POST /v1/trajectories:score accepts."
    )
    trajectory_time_budget_s: float = Field(
        default=60.0,
        gt=0,
        description="Longest wall-clock time (s) one POST /v1/trajectories:optimize may run.",
    )

    job_engine: Literal["procrastinate", "builtin"] = Field(
        default="procrastinate",
        description="PostgreSQL with HPINN_JOB_EXECUTOR=worker: procrastinate dispatches "
        "training jobs to `hpinn worker` (LISTEN/NOTIFY, retries, stalled-worker detection); "
        "builtin: the in-process claim loop polls the jobs table instead (SQLite always).",
    )
    job_stalled_after_s: float = Field(
        default=30.0,
        ge=2,
        description="procrastinate: a worker without heartbeat for this long is stalled and its "
        "jobs are retried elsewhere (workers beat every third of it).",
    )
    artifacts_url: str = Field(
        default="",
        description="Where model versions, datasets and training state are kept beyond this "
        "process: empty: the data directory alone; db: the database too (chunked, "
        "content-addressed by sha256), each process's data directory being its local cache.",
    )

    database_connect_timeout_s: float = Field(
        default=5.0,
        gt=0,
        le=300,
        description="Seconds the start-up waits for the database before it stops with one line "
        "naming HPINN_DATABASE_URL (and the PostgreSQL connect timeout).",
    )
    bounds_r_max_factor: float = Field(
        default=1.25,
        gt=0,
        description="Largest accepted handle extension r, as a multiple of the serving model's "
        "handle_length.",
    )
    bounds_psi_min_deg: float = Field(
        default=-90.0,
        ge=-180,
        le=180,
        description="Smallest accepted handle angle ψ (degrees from the downward vertical).",
    )
    bounds_psi_max_deg: float = Field(
        default=180.0,
        ge=-180,
        le=180,
        description="Largest accepted handle angle ψ (degrees; handles pass the horizontal, 90).",
    )
    bounds_depth_factor: float = Field(
        default=1.0,
        gt=0,
        description="Largest accepted depth, as a multiple of the front end's reach "
        "(bounds_r_max_factor · handle_length + dipper_length).",
    )
    bounds_speed_factor: float = Field(
        default=10.0,
        gt=0,
        description="Given speeds |ṙ| and |r·ψ̇| accepted up to this multiple of the shovel's "
        "speed limits.",
    )
    bounds_accel_factor: float = Field(
        default=100.0,
        gt=0,
        description="Given accelerations |r̈| and |r·ψ̈| accepted up to this multiple of the "
        "shovel's acceleration limits.",
    )
    bounds_force_factor: float = Field(
        default=10.0,
        gt=0,
        description="Measured forces accepted up to this multiple of the shovel's force limits.",
    )
    bounds_dt_min_s: float = Field(
        default=1e-4, gt=0, description="Smallest accepted sampling interval dt (s)."
    )
    bounds_dt_max_s: float = Field(
        default=10.0, gt=0, description="Largest accepted sampling interval dt (s)."
    )

    @field_validator("default_checkpoint", mode="before")
    @classmethod
    def _empty_checkpoint_is_none(cls, value: Any) -> Any:
        if isinstance(value, str) and value.strip().lower() in {"", "none", "null"}:
            return None
        return value

    @field_validator("artifacts_url", mode="after")
    @classmethod
    def _known_store(cls, value: str) -> str:
        from app.artifacts.store import parse_artifacts_url

        parse_artifacts_url(value)
        return value.strip()

    @field_validator("database_url", mode="after")
    @classmethod
    def _psycopg_driver(cls, value: str) -> str:
        for prefix in ("postgresql://", "postgres://"):
            if value.startswith(prefix):
                return "postgresql+psycopg://" + value[len(prefix) :]
        return value

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if not self.database_url:
            url = f"sqlite:///{(self.data_dir / 'hpinn.db').as_posix()}"
            object.__setattr__(self, "database_url", url)
        if self.bounds_dt_max_s <= self.bounds_dt_min_s:
            raise ValueError("HPINN_BOUNDS_DT_MAX_S must exceed HPINN_BOUNDS_DT_MIN_S")
        if self.bounds_psi_max_deg <= self.bounds_psi_min_deg:
            raise ValueError("HPINN_BOUNDS_PSI_MAX_DEG must exceed HPINN_BOUNDS_PSI_MIN_DEG")
        if self.bootstrap_admin_key is not None:
            from app.keys.service import key_format_error

            problem = key_format_error(self.bootstrap_admin_key.get_secret_value())
            if problem is not None:
                raise ValueError(f"HPINN_BOOTSTRAP_ADMIN_KEY: {problem}")
        insecure = self.env == "production" and not self.auth_enabled
        if insecure and not self.allow_unauthenticated_production:
            raise ValueError(
                "HPINN_AUTH_ENABLED=false is refused when HPINN_ENV=production; set "
                "HPINN_ALLOW_UNAUTHENTICATED_PRODUCTION=true as well if you really mean it"
            )
        return self

    @property
    def is_sqlite(self) -> bool:
        """True when the database is a SQLite file (or in-memory) database."""
        return self.database_url.startswith("sqlite")

    @property
    def uses_task_engine(self) -> bool:
        """True when procrastinate dispatches training jobs (PostgreSQL, ``job_executor=worker``
        and ``job_engine=procrastinate``); otherwise the in-process ``JobRuntime`` claims them."""
        return (
            not self.is_sqlite
            and self.job_executor == "worker"
            and self.job_engine == "procrastinate"
        )

    @property
    def models_dir(self) -> Path:
        """Where registered model versions are stored: ``<data_dir>/models``."""
        return self.data_dir / "models"


def get_settings() -> Settings:
    """Read the settings from the environment (and ``.env``) now; no caching, no singleton."""
    return Settings()
