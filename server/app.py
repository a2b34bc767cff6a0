"""FastAPI app factory: one router per resource under ``/api/v1``, ``/metrics``, and the
dashboard (static files, no CDN) at ``/``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from server.api import archive, calibration, health, ingest, objects, rsus, warnings

if TYPE_CHECKING:
    from server.service import BackOffice

STATIC = Path(__file__).resolve().parent / "static"
API_PREFIX = "/api/v1"


def create_app(backoffice: BackOffice) -> FastAPI:
    """Build the ASGI app serving ``backoffice`` (its state is ``app.state.backoffice``)."""
    app = FastAPI(
        title="RSU back office",
        version="1",
        description="Ingest, hourly CSV archive, images and queries of roadside units.",
    )
    app.state.backoffice = backoffice
    for module in (rsus, objects, warnings, calibration, archive, ingest, health):
        app.include_router(module.router, prefix=API_PREFIX)
    app.include_router(health.metrics_router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def dashboard() -> FileResponse:
        return FileResponse(STATIC / "index.html", media_type="text/html")

    return app
