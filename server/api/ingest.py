"""``POST /api/v1/ingest`` (one message: JSON, CBOR or an HMAC envelope) and
``POST /api/v1/images/{rsu_id}?ts=`` (a JPEG body); both need a write token."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import JSONResponse

from rsu.messages import MAX_IMAGE_BYTES, TS_MAX, TS_MIN
from server.api.deps import backoffice, check_rsu_id, require_write
from server.archive import ArchiveError

router = APIRouter(tags=["ingest"], dependencies=[Depends(require_write)])


@router.post(
    "/ingest",
    summary="Ingest one message (application/json, application/cbor or an HMAC envelope)",
    responses={422: {"description": "rejected; detail.reason names why"}},
)
async def ingest(request: Request) -> Any:
    bo = backoffice(request)
    body = await request.body()
    out = bo.pipeline.handle_payload(body, "http")
    if out.accepted:
        # The answer acknowledges the message: its rows reach the kernel first, so a crash
        # of this process (kill -9) after the answer cannot lose what the edge deleted.
        try:
            bo.writer.flush(out.message.rsu_id if out.message is not None else None)
        except ArchiveError as exc:
            return JSONResponse(
                {"detail": {"reason": "archive_error", "message": str(exc)}},
                status_code=503,
                headers={"Retry-After": "5"},
            )
        return {"accepted": True, "verdict": out.reason}
    if out.reason == "duplicate":
        # Idempotent resend: already stored once.
        return {"accepted": False, "verdict": "duplicate"}
    if out.reason == "archive_error":
        # The server's disk, not the message: 503 so store-and-forward keeps it and retries.
        return JSONResponse(
            {"detail": {"reason": out.reason, "message": out.detail}},
            status_code=503,
            headers={"Retry-After": "5"},
        )
    return JSONResponse({"detail": {"reason": out.reason, "message": out.detail}}, status_code=422)


@router.post("/images/{rsu_id}", summary="Store one JPEG snapshot under its ts")
async def upload_image(
    request: Request, rsu_id: str, ts: float = Query(..., ge=TS_MIN, le=TS_MAX)
) -> dict[str, Any]:
    check_rsu_id(rsu_id)
    bo = backoffice(request)
    if ts > bo.clock() + bo.config.limits.max_future_s:
        raise HTTPException(422, f"ts {ts} is in the future")
    body = await request.body()
    if len(body) > MAX_IMAGE_BYTES:
        raise HTTPException(413, f"image larger than {MAX_IMAGE_BYTES} bytes")
    if not body.startswith(b"\xff\xd8"):
        raise HTTPException(422, "body is not a JPEG (no FF D8 marker)")
    path = bo.writer.write_image(rsu_id, ts, body)
    return {"stored": path.relative_to(bo.writer.root).as_posix(), "bytes": len(body)}
