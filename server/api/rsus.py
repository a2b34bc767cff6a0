"""``GET /api/v1/rsus`` (every RSU: last seen, calibration version, rates, loss counters)
and ``GET /api/v1/rsus/{rsu_id}/live`` (the dashboard's feed, from memory)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request

from server.api.deps import backoffice, check_rsu_id, require_read

router = APIRouter(tags=["rsus"], dependencies=[Depends(require_read)])


def _loss(counters: dict[str, Any], rsu_id: str) -> dict[str, int]:
    out = {"gaps": 0, "duplicates": 0, "out_of_order": 0, "restarts": 0}
    for name, s in counters["streams"].items():
        if name.split("/", 1)[0] == rsu_id:
            for k in out:
                out[k] += s[k]
    return out


@router.get("/rsus", summary="Every RSU seen or archived, with rates and loss counters")
def list_rsus(request: Request) -> dict[str, Any]:
    bo = backoffice(request)
    counters = bo.pipeline.counters()
    rsus = []
    for rsu_id in bo.state.rsu_ids():
        snap = bo.state.snapshot(rsu_id) or {"rsu_id": rsu_id}
        snap["loss"] = _loss(counters, rsu_id)
        rsus.append(snap)
    return {"rsus": rsus, "now": bo.clock()}


@router.get("/rsus/{rsu_id}/live", summary="Newest objects, recent warnings and calibration")
def live(request: Request, rsu_id: str) -> dict[str, Any]:
    check_rsu_id(rsu_id)
    doc = backoffice(request).state.live(rsu_id)
    if doc is None:
        raise HTTPException(404, f"no RSU {rsu_id!r} has been seen")
    return doc
