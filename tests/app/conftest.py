"""Fixtures of the service tests: SQLite AND PostgreSQL, a real checkpoint, keys, clients.

* ``backend_url`` (session, parametrised ``sqlite`` | ``postgres``): a fresh database per test
  session. PostgreSQL: ``HPINN_TEST_POSTGRES_URL`` (default
  ``postgresql+psycopg://postgres@127.0.0.1:5432/test``) is only the maintenance connection; a
  uniquely named database is CREATEd for the session and DROPped afterwards, so concurrent
  runs never collide. If the server is unreachable the postgres tests FAIL when ``CI=true``
  and are skipped (with the reason) otherwise.
* ``checkpoint`` / ``other_checkpoint`` (session): small but real, untrained HPINN checkpoints
  (``hpinn.models.build_model`` + ``hpinn.checkpoint.save_checkpoint``) with different
  weights; ``make_checkpoint(path, name=..., version=..., seed=...)`` makes more.
* ``model_cache`` (session): one ModelCache shared by every app, so the model loads once.
* ``settings`` (session): settings on the session database and data directory, the default
  checkpoint ``checkpoint`` (model ``test-hpinn``, alias production) and
  ``job_executor="worker"`` (no job thread; job tests use
  ``settings.model_copy(update={"job_executor": "local"})``).
* ``make_client(settings)``: a started TestClient (lifespan run) for any settings, stopped
  after the test; ``client`` (session): one started app for ``settings``, shared.
* ``admin_key`` / ``predict_key``: fresh keys (plaintext) in the database;
  ``admin_headers`` / ``predict_headers``: their ``Authorization`` headers.
"""

from __future__ import annotations

import os
import uuid
import warnings
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import NamedTuple

import pytest
import torch
from sqlalchemy import Engine, create_engine, func, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker
from starlette.exceptions import StarletteDeprecationWarning

from app.core.db import make_engine, make_session_factory, session_scope
from app.core.settings import Settings
from app.keys.service import create_key
from app.main import create_app
from app.predictions.writer import RunWriter
from app.registry.models import ModelVersion
from app.registry.runtime import ModelCache
from hpinn.checkpoint import Manifest, save_checkpoint
from hpinn.models import Normalisation, build_model, model_config_dict
from hpinn.physics.config import load_material, load_shovel

with warnings.catch_warnings():
    # starlette's TestClient warns that it would prefer httpx2; httpx is what we ship.
    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from fastapi.testclient import TestClient

POSTGRES_MAINTENANCE_URL = os.environ.get(
    "HPINN_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
TEST_MODEL = "test-hpinn"

MakeCheckpoint = Callable[..., Path]
MakeClient = Callable[[Settings], TestClient]


def _normalisation() -> Normalisation:
    """Scales of a WK-55 dig cycle (orders of magnitude; the model is untrained anyway)."""
    return Normalisation(
        input_mean=(0.5, 10.0, 0.1, 0.2, 0.0, 0.0, 1.0),
        input_scale=(0.3, 1.5, 0.1, 0.2, 0.1, 0.1, 1.0),
        force_mean=(1.0e6, 4.0e5),
        force_scale=(3.0e5, 2.0e5),
        generalized_scale=(5.0e6, 3.0e5),
        power_scale=1.0e6,
        resistance_scale=2.0e5,
        mass_scale=(1.0e7, 2.0e5),
    )


def write_checkpoint(
    path: Path, *, name: str = TEST_MODEL, version: str = "1", seed: int = 0
) -> Path:
    """Save a small untrained HPINN for the WK-55 shovel (with drive limits) at ``path``."""
    shovel, material = load_shovel("wk55"), load_material("ore")
    norm = _normalisation()
    torch.manual_seed(seed)
    # no motion denoiser: the window-history tests check the causal recurrent state exactly
    # (docs/service.md); the denoiser itself is tested in tests/physics and tests/models
    model = build_model(
        "hpinn",
        {"hidden": 8, "normal_lstm_layers": 1, "motion_smoothing": 0.0},
        shovel,
        material,
        norm,
    )
    save_checkpoint(
        model,
        path,
        kind="hpinn",
        name=name,
        version=version,
        architecture=model_config_dict(model),
        normalisation=norm.to_dict(),
        shovel=shovel,
        material=material,
        data_fingerprint="0" * 64,
        metrics={"test": {"note": "untrained test model"}},
        training={"seed": seed, "epochs": 0},
    )
    return path


@pytest.fixture(scope="session")
def make_checkpoint() -> MakeCheckpoint:
    return write_checkpoint


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt") / "test-hpinn", seed=0)


@pytest.fixture(scope="session")
def other_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_checkpoint(tmp_path_factory.mktemp("ckpt2") / "test-hpinn-2", version="2", seed=1)


@pytest.fixture(scope="session")
def model_cache() -> ModelCache:
    return ModelCache(capacity=8)


def _postgres_database() -> Iterator[str]:
    maintenance = make_url(POSTGRES_MAINTENANCE_URL)
    if maintenance.drivername in {"postgresql", "postgres"}:
        maintenance = maintenance.set(drivername="postgresql+psycopg")
    engine = create_engine(maintenance, isolation_level="AUTOCOMMIT")
    name = f"hpinn_test_{uuid.uuid4().hex[:12]}"
    try:
        with engine.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
    except OperationalError as exc:
        engine.dispose()
        reason = f"PostgreSQL unreachable at {POSTGRES_MAINTENANCE_URL}: {exc.orig}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(reason)
        pytest.skip(reason)
    try:
        yield maintenance.set(database=name).render_as_string(hide_password=False)
    finally:
        with engine.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        engine.dispose()


@pytest.fixture(
    scope="session", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def backend_url(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[str]:
    """A fresh, empty database for the test session (one per backend)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path_factory.mktemp('sqlite') / 'hpinn.db'}"
    else:
        yield from _postgres_database()


@pytest.fixture(scope="session")
def data_dir(backend_url: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("data")


@pytest.fixture(scope="session")
def settings(backend_url: str, data_dir: Path, checkpoint: Path) -> Settings:
    return Settings(
        database_url=backend_url,
        data_dir=data_dir,
        default_checkpoint=checkpoint,
        job_executor="worker",
        auth_enabled=True,
        _env_file=None,  # type: ignore[call-arg]
    )


@pytest.fixture
def make_client(model_cache: ModelCache) -> Iterator[MakeClient]:
    """Start apps (lifespan included) for any settings; all are stopped after the test."""
    with ExitStack() as stack:

        def make(settings: Settings) -> TestClient:
            client = TestClient(create_app(settings, model_cache=model_cache))
            return stack.enter_context(client)

        yield make


@pytest.fixture(scope="session")
def client(settings: Settings, model_cache: ModelCache) -> Iterator[TestClient]:
    """One started app per backend for the whole session (apps start in ~0.5 s; sharing one
    keeps the suite fast). Tests that need other settings use ``make_client``."""
    with TestClient(create_app(settings, model_cache=model_cache)) as started:
        yield started


def _key(settings: Settings, scope: str) -> str:
    engine = make_engine(settings.database_url)
    try:
        with session_scope(make_session_factory(engine)) as session:
            return create_key(session=session, scope=scope, name=f"test {scope}").plaintext
    finally:
        engine.dispose()


@pytest.fixture
def admin_key(client: TestClient, settings: Settings) -> str:
    return _key(settings, "admin")


@pytest.fixture
def predict_key(client: TestClient, settings: Settings) -> str:
    return _key(settings, "predict")


@pytest.fixture
def admin_headers(admin_key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {admin_key}"}


@pytest.fixture
def predict_headers(predict_key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {predict_key}"}


def manifest_of(path: Path) -> Manifest:
    """The manifest of a checkpoint directory (helper for tests)."""
    return Manifest.model_validate_json((path / "manifest.json").read_text(encoding="utf-8"))


class RunStore(NamedTuple):
    """A run writer of a test's own on the session's database (:func:`run_store`)."""

    engine: Engine
    factory: sessionmaker[Session]
    version_id: int  # the first registered model version (the client's start-up registers it)
    writer: RunWriter


@pytest.fixture
def run_store(client: TestClient, settings: Settings) -> Iterator[RunStore]:
    """An engine, its session factory, the first model version's id and an open `RunWriter`
    of their own; the writer is closed (again: closing twice is harmless) and the engine
    disposed after the test."""
    engine = make_engine(settings.database_url)
    factory = make_session_factory(engine)
    with factory() as session:
        version_id = session.scalar(select(func.min(ModelVersion.id)))
    assert version_id is not None
    writer = RunWriter(engine)
    writer.open()
    try:
        yield RunStore(engine, factory, version_id, writer)
    finally:
        writer.close()
        engine.dispose()
