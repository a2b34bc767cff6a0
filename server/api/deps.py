"""Shared dependencies of the routers: the running back office, tokens, time parsing."""

from __future__ import annotations

import hmac
import re
from datetime import datetime, timezone
from typing import TYPE_CHECKING

from fastapi import Header, HTTPException, Request

from rsu.messages import RSU_ID_PATTERN

if TYPE_CHECKING:
    from server.service import BackOffice

_RSU_RE = re.compile(RSU_ID_PATTERN)


def backoffice(request: Request) -> BackOffice:
    return request.app.state.backoffice


def _token_ok(authorization: str | None, tokens: list[str]) -> bool:
    if not authorization or not authorization.startswith("Bearer "):
        return False
    given = authorization[7:].strip().encode()
    # compare against every token (constant time each) so timing reveals nothing
    ok = False
    for t in tokens:
        ok |= hmac.compare_digest(given, t.encode())
    return ok


def require_write(request: Request, authorization: str | None = Header(None)) -> None:
    """Anything that writes or deletes needs one of ``auth.write_tokens``."""
    tokens = backoffice(request).config.auth.write_tokens
    if not tokens:
        raise HTTPException(403, "writes over HTTP are disabled: no auth.write_tokens configured")
    if not _token_ok(authorization, tokens):
        raise HTTPException(401, "missing or wrong bearer token", {"WWW-Authenticate": "Bearer"})


def require_read(request: Request, authorization: str | None = Header(None)) -> None:
    """Reads are open unless ``auth.read_tokens`` lists tokens (write tokens also read)."""
    auth = backoffice(request).config.auth
    if not auth.read_tokens:
        return
    if not _token_ok(authorization, auth.read_tokens + auth.write_tokens):
        raise HTTPException(401, "missing or wrong bearer token", {"WWW-Authenticate": "Bearer"})


def check_rsu_id(rsu_id: str | None) -> str | None:
    if rsu_id is not None and not _RSU_RE.match(rsu_id):
        raise HTTPException(422, f"rsu_id {rsu_id!r} does not match [A-Za-z0-9_-]{{1,64}}")
    return rsu_id


def parse_time(value: str | None, name: str) -> float | None:
    """UTC epoch seconds from ``value``: a number, or ISO 8601 (naive means UTC)."""
    if value is None or value == "":
        return None
    try:
        t = float(value)
    except ValueError:
        try:
            dt = datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError:
            raise HTTPException(
                422, f"{name}={value!r} is neither epoch seconds nor an ISO 8601 time"
            ) from None
        if dt.tzinfo is None:
            dt = dt.replace(tzinfo=timezone.utc)
        t = dt.timestamp()
    if t != t or t in (float("inf"), float("-inf")) or t < 0:
        raise HTTPException(422, f"{name}={value!r} is not a valid time")
    return t
