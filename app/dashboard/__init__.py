"""The operations dashboard: server-rendered pages over the stored predictions, the model
registry and the training jobs, in the service's own process (docs/dashboard.md)."""

from __future__ import annotations

from fastapi import FastAPI

__all__ = ["install"]


def install(app: FastAPI) -> None:
    """Add the dashboard's routes (pages, JSON for live updates, local assets) to ``app``."""
    from app.dashboard.router import router

    app.include_router(router)
