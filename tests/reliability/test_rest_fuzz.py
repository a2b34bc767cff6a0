"""REST parameter fuzzing: schemathesis generates requests from the server's own OpenAPI
spec (every documented path, parameter and body) and checks that none is answered with a
5xx — bad parameters must be a 4xx naming the reason. Bounded by ``max_examples`` per
operation; runs in-process over ASGI (no socket)."""

from __future__ import annotations

import time

import pytest

schemathesis = pytest.importorskip("schemathesis", reason="pip install schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.checks import not_a_server_error  # noqa: E402

from rsu.messages import encode  # noqa: E402

from .conftest import TOKEN, make_office, objects_msg, warnings_msg  # noqa: E402

MAX_EXAMPLES = 40


def test_no_request_gets_a_server_error(tmp_path) -> None:
    bo = make_office(tmp_path / "archive")
    now = time.time()
    for s in range(20):  # something to read back
        bo.pipeline.handle_payload(encode(objects_msg(s, now - 100 + s, 3)), "http")
        bo.pipeline.handle_payload(encode(warnings_msg(s, now - 100 + s)), "http")
    bo.writer.flush()
    schema = schemathesis.openapi.from_asgi("/openapi.json", bo.app)
    operations, calls, failures = fuzz(schema)
    bo.writer.close()
    assert operations >= 10
    assert calls >= operations * 5
    assert not failures, "\n".join(failures)


def fuzz(schema) -> tuple[int, int, list[str]]:
    """Run every operation of ``schema``; returns (operations, calls, failures)."""
    from hypothesis import given

    failures: list[str] = []
    calls = [0]
    operations = 0

    def runner(op):
        auth = {"Authorization": f"Bearer {TOKEN}"} if op.method.upper() == "POST" else None

        @given(case=op.as_strategy())
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        def run(case) -> None:
            calls[0] += 1
            # with the write token on POSTs, so the ingest and retention bodies get in
            case.call_and_validate(headers=auth, checks=[not_a_server_error])

        return run

    for result in schema.get_all_operations():
        op = result.ok()
        operations += 1
        try:
            runner(op)()
        except Exception as exc:  # collect every operation's failure, then report all
            failures.append(f"{op.method.upper()} {op.path}: {str(exc)[:600]}")
    return operations, calls[0], failures


def test_the_fuzzer_does_catch_a_server_error() -> None:
    from fastapi import FastAPI, Query

    app = FastAPI()

    @app.get("/items")
    def items(n: int = Query(0)) -> dict:
        return {"inverse": 1 / n}  # n=0 -> 500

    _, calls, failures = fuzz(schemathesis.openapi.from_asgi("/openapi.json", app))
    assert calls >= 1 and len(failures) == 1 and "/items" in failures[0]
