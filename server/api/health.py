"""``GET /api/v1/healthz`` and ``GET /metrics`` (Prometheus text)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from server import metrics
from server.api.deps import backoffice

router = APIRouter(tags=["health"])
metrics_router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness: receivers running, archive writable")
def healthz(request: Request) -> dict[str, Any]:
    bo = backoffice(request)
    udp_alive = bo.udp is None or (bo.udp._thread is not None and bo.udp._thread.is_alive())
    failing = bo.writer.failing
    return {
        "status": "ok" if udp_alive and failing is None else "degraded",
        "archive_writable": failing is None,
        "archive_error": failing,
        "archive_failing_since": bo.writer.failing_since,
        "archive_write_errors": bo.writer.stats.write_errors,
        "uptime_s": round(bo.clock() - bo.started_at, 3),
        "udp_port": None if bo.udp is None else bo.udp.port,
        "udp_alive": udp_alive,
        "udp_kernel_drops": None if bo.udp is None else bo.udp.kernel_drops(),
        "zenoh": bo.zenoh is not None,
        "archive": str(bo.writer.root),
        "open_files": len(bo.writer.open_files),
    }


@metrics_router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
def prometheus(request: Request) -> PlainTextResponse:
    return PlainTextResponse(
        metrics.render(backoffice(request)), media_type="text/plain; version=0.0.4"
    )
