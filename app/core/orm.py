"""Import every ORM module so that ``Base.metadata`` knows every table (Alembic, tests)."""

from __future__ import annotations

import app.artifacts.models
import app.datasets.models
import app.jobs.models
import app.keys.models
import app.predictions.models
import app.registry.models
import app.trajectories.models
from app.core.db import Base

__all__ = ["Base", "metadata"]

metadata = Base.metadata

_MODULES = (
    app.keys.models,
    app.registry.models,
    app.predictions.models,
    app.datasets.models,
    app.jobs.models,
    app.trajectories.models,
    app.artifacts.models,
)
