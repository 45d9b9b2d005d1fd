"""Settings: HPINN_ environment variables, .env, defaults and checks."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.core.settings import Settings, get_settings
from app.main import create_app
from app.registry.runtime import ModelCache


def test_defaults(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    s = Settings(_env_file=None)  # type: ignore[call-arg]
    assert s.database_url == "sqlite:///var/hpinn.db"
    assert (s.host, s.port, s.env, s.auth_enabled) == ("127.0.0.1", 8000, "development", True)
    assert (s.max_window_steps, s.max_batch_windows) == (4096, 1024)
    assert s.max_body_bytes == 32 * 1024 * 1024 and s.max_upload_bytes == 256 * 1024 * 1024
    assert s.job_executor == "local" and s.job_max_concurrency == 1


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


README = Path(__file__).resolve().parents[2] / "README.md"
NOT_SETTINGS = {"HPINN_MIGRATIONS_DIR", "HPINN_MIGRATE", "HPINN_DB_WAIT_TIMEOUT"}


def _readme_settings_table() -> dict[str, tuple[str, str]]:
    """``HPINN_X -> (default, meaning)`` from the README's "Settings" table."""
    text = README.read_text(encoding="utf-8")
    section = text.split("\n## Settings\n", 1)[1].split("\n## ", 1)[0]
    rows: dict[str, tuple[str, str]] = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].startswith("`HPINN_"):
            rows[cells[0].strip("`")] = (cells[1], cells[2])
    return rows


def test_every_setting_is_documented_in_the_readme_table() -> None:
    table = _readme_settings_table()
    fields = {f"HPINN_{name.upper()}": field for name, field in Settings.model_fields.items()}
    assert set(table) == set(fields), {
        "undocumented": sorted(set(fields) - set(table)),
        "not settings": sorted(set(table) - set(fields)),
    }
    for name, (default, meaning) in table.items():
        assert default and len(meaning) > 20, name
    section = README.read_text(encoding="utf-8").split("\n## Settings\n", 1)[1]
    for name in NOT_SETTINGS:
        assert f"`{name}`" in section, name


@pytest.mark.parametrize(
    "name",
    [n for n, f in Settings.model_fields.items() if f.default_factory is None],
)
def test_readme_defaults_match_the_code(name: str) -> None:
    default = Settings.model_fields[name].default
    documented = _readme_settings_table()[f"HPINN_{name.upper()}"][0]
    if default is None or default == "":
        assert documented.startswith(("unset", "empty")), (name, documented)
    elif isinstance(default, bool):
        assert documented == f"`{str(default).lower()}`", (name, documented)
    elif isinstance(default, Path):
        assert documented == f"`./{default.as_posix()}`", (name, documented)
    else:
        assert documented.split(" ")[0] == f"`{default}`", (name, documented)


@pytest.mark.parametrize("keep", [True, False])
def test_the_app_keeps_freed_memory_only_when_set(
    keep: bool, settings: Settings, model_cache: ModelCache, monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.main

    calls: list[bool] = []

    def record() -> bool:
        calls.append(True)
        return True

    monkeypatch.setattr(app.main, "keep_freed_memory", record)
    create_app(settings.model_copy(update={"keep_freed_memory": keep}), model_cache=model_cache)
    assert calls == ([True] if keep else [])
