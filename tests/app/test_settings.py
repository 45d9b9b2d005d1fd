"""Settings: HPINN_ environment variables, .env, defaults and checks."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.core.settings import Settings, get_settings


def test_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    s = Settings(_env_file=None)  # type: ignore[call-arg]
    assert s.database_url == "sqlite:///var/hpinn.db"
    assert (s.host, s.port, s.env, s.auth_enabled) == ("127.0.0.1", 8000, "development", True)
    assert (s.max_window_steps, s.max_batch_windows) == (4096, 1024)
    assert s.max_body_bytes == 16 * 1024 * 1024 and s.max_upload_bytes == 256 * 1024 * 1024
    assert s.job_executor == "local" and s.job_max_concurrency == 1 and s.redis_url is None


def test_environment_and_dotenv(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".env").write_text("HPINN_PORT=9001\nHPINN_MAX_BATCH_WINDOWS=7\n")
    monkeypatch.setenv("HPINN_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.setenv("HPINN_DATABASE_URL", "postgresql://u@db:5432/hpinn")
    monkeypatch.setenv("HPINN_DEFAULT_CHECKPOINT", "")
    monkeypatch.setenv("HPINN_JOB_EXECUTOR", "worker")
    s = get_settings()
    assert s.port == 9001 and s.max_batch_windows == 7
    assert s.database_url == "postgresql+psycopg://u@db:5432/hpinn"
    assert s.default_checkpoint is None and s.job_executor == "worker"
    assert s.data_dir == tmp_path / "d"


def test_sqlite_default_follows_data_dir(tmp_path: Path) -> None:
    s = Settings(data_dir=tmp_path, _env_file=None)  # type: ignore[call-arg]
    assert s.database_url == f"sqlite:///{tmp_path}/hpinn.db" and s.is_sqlite


@pytest.mark.parametrize(
    ("key", "value"),
    [("port", 0), ("max_window_steps", 2), ("job_executor", "celery"), ("env", "staging")],
)
def test_invalid_values_name_the_setting(key: str, value: object) -> None:
    with pytest.raises(ValueError, match=key):
        Settings.model_validate({key: value})
