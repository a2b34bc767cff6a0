"""``GET /api/v1/warnings``: archived warning rows (kind filter, bbox), paged."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response

from server.api.deps import require_read
from server.api.records import LIMIT_DOC, records_response
from server.query import MAX_LIMIT

router = APIRouter(tags=["warnings"], dependencies=[Depends(require_read)])


@router.get(
    "/warnings",
    summary="Warning rows from the hourly archive",
    response_description='{"count", "next_cursor", "rows": [{column: value}]} or "columns"',
)
def get_warnings(
    request: Request,
    rsu_id: str | None = Query(None, description="one RSU (default: all)"),
    start: str | None = Query(None, description="epoch s or ISO 8601 (default: end - 1 h)"),
    end: str | None = Query(None, description="epoch s or ISO 8601, exclusive (default: now)"),
    kind: str | None = Query(None, description="comma-separated kinds (ttc, pet, ...)"),
    bbox: str | None = Query(None, description="min_lat,min_lon,max_lat,max_lon (degrees)"),
    limit: int = Query(1000, ge=1, le=MAX_LIMIT, description=LIMIT_DOC),
    cursor: str | None = Query(None, description="next_cursor of the previous page"),
    format: Literal["json", "csv"] = Query("json", description="JSON or raw CSV rows"),  # noqa: A002
    layout: Literal["rows", "columns"] = Query(
        "rows", description="JSON layout: a list of row objects, or one array per column"
    ),
) -> Response:
    return records_response(
        request, "warnings", rsu_id, start, end, kind, bbox, limit, cursor, format, layout
    )
