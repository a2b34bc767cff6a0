"""``GET /api/v1/calibration?rsu_id``: latest camera and its convergence history."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request

from server.api.deps import backoffice, check_rsu_id, require_read
from server.archive import read_calibrations

router = APIRouter(tags=["calibration"], dependencies=[Depends(require_read)])


@router.get("/calibration", summary="Latest calibration of an RSU and every earlier version")
def calibration(
    request: Request,
    rsu_id: str = Query(..., description="the RSU"),
    history: bool = Query(True, description="include every stored calibration message"),
) -> dict[str, Any]:
    check_rsu_id(rsu_id)
    docs = read_calibrations(backoffice(request).writer.root, rsu_id)
    if not docs:
        raise HTTPException(404, f"no calibration stored for {rsu_id!r}")
    out: dict[str, Any] = {"rsu_id": rsu_id, "latest": docs[-1], "versions": len(docs)}
    if history:
        out["history"] = docs
    return out
