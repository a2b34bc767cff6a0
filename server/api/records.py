"""The query logic shared by the objects and warnings routers."""

from __future__ import annotations

from fastapi import HTTPException, Request, Response

from server.api.deps import backoffice, check_rsu_id, parse_time
from server.query import MAX_LIMIT, Query, QueryError, run_query


def records_response(
    request: Request,
    table: str,
    rsu_id: str | None,
    start: str | None,
    end: str | None,
    classes: str | None,
    bbox: str | None,
    limit: int,
    cursor: str | None,
    fmt: str,
    layout: str = "rows",
) -> Response:
    bo = backoffice(request)
    check_rsu_id(rsu_id)
    t_end = parse_time(end, "end")
    t_start = parse_time(start, "start")
    if t_end is None:
        t_end = bo.clock() + bo.config.limits.max_future_s
    if t_start is None:
        t_start = t_end - 3600.0
    cls_set = None
    if classes:
        cls_set = frozenset(c.strip() for c in classes.split(",") if c.strip())
    box = None
    if bbox:
        try:
            vals = tuple(float(v) for v in bbox.split(","))
        except ValueError:
            raise HTTPException(422, f"bbox={bbox!r}: four comma-separated numbers") from None
        if len(vals) != 4:
            raise HTTPException(422, "bbox needs four numbers: min_lat,min_lon,max_lat,max_lon")
        box = vals  # type: ignore[assignment]
    try:
        q = Query(
            table=table,
            start=t_start,
            end=t_end,
            rsu_id=rsu_id,
            classes=cls_set,
            bbox=box,
            limit=limit,
            cursor=cursor,
        )
        page = run_query(
            bo.writer.root,
            q,
            before_read=lambda rid, hours: bo.writer.flush(rid, hours, quiet=True),
            as_csv=fmt == "csv",
            columnar=fmt == "json" and layout == "columns",
        )
    except QueryError as exc:
        raise HTTPException(422, str(exc)) from None
    # The cursor and count also travel as headers, so clients can page without parsing.
    headers = {"X-Count": str(page.count)}
    if page.next_cursor:
        headers["X-Next-Cursor"] = page.next_cursor
    if fmt == "csv":
        from server.archive import KINDS

        header = ",".join(KINDS[table][1])
        body = header + "\n" + "".join(line + "\n" for line in page.raw_lines or [])
        return Response(body, media_type="text/csv", headers=headers)
    return Response(page.to_json(), media_type="application/json", headers=headers)


LIMIT_DOC = f"rows per page, 1..{MAX_LIMIT}"
