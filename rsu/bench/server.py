"""``rsu bench server``: UDP ingest throughput/loss and REST query latency of the back office.

Phase 1 starts the server in its own process (its own GIL, as in production) on
127.0.0.1 and sends objects messages over UDP, chunked at ``--mtu``, paced at ``--rate``
object records per second for ``--duration`` seconds; then it reads the server's counters:
records archived, sequence gaps, rejections. Phase 2 writes ``--query-rows`` rows of one RSU
into one closed hour of the same archive and times ``GET /api/v1/objects`` paging through
that hour (``limit`` 10,000), as JSON and as CSV.

Acceptance (issue 6): >= 20,000 records/s for 60 s with zero loss (``--duration 60``), and
the one-hour query (~100k rows) in <= 1 s.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any

from rsu.bench.report import emit, format_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("server", help="back-office UDP ingest and REST query benchmark")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument("--duration", type=float, default=10.0, help="UDP send time, s (default 10)")
    p.add_argument("--rate", type=float, default=20000.0, help="object records/s (default 20000)")
    p.add_argument("--objects-per-message", type=int, default=10, help="records per message")
    p.add_argument("--mtu", type=int, default=1400, help="datagram size limit, bytes")
    p.add_argument("--query-rows", type=int, default=100_000, help="rows in the queried hour")
    p.set_defaults(func=run)


def _serve(archive: str, conn: Any) -> None:
    """Server process: run a BackOffice until told to stop; report its counters."""
    from server.config import config_from_dict
    from server.service import BackOffice

    cfg = config_from_dict(
        {
            "archive": {"path": archive},
            "udp": {"host": "127.0.0.1", "port": 0, "rcvbuf_bytes": 64 * 1024 * 1024},
            "http": {"host": "127.0.0.1", "port": 0},
        }
    )
    bo = BackOffice(cfg).start()
    http_port = bo.start_http()
    assert bo.udp is not None
    conn.send({"udp_port": bo.udp.port, "http_port": http_port, "rcvbuf": bo.udp.rcvbuf_bytes})
    conn.recv()  # stop
    bo.stop()
    conn.send(bo.pipeline.counters())


def _message(seq: int, ts: float, k: int) -> Any:
    from rsu.messages import ObjectRecord, ObjectsMessage

    return ObjectsMessage(
        rsu_id="bench-udp",
        seq=seq,
        ts=ts,
        frame=seq,
        calib_version=1,
        objects=[
            ObjectRecord(
                id=(seq * k + i) % 100_000,
                cls="car",
                conf=0.9,
                x_m=-3.5 + i,
                y_m=20.0 + seq % 50,
                lat=47.3769 + i * 1e-5,
                lon=8.5417,
                heading_deg=12.5,
                speed_mps=13.9,
                accel_mps2=0.1,
                length_m=4.5,
                width_m=1.8,
                height_m=1.5,
                pos_std_m=0.3,
            )
            for i in range(k)
        ],
    )


def _payload_template(k: int) -> str:
    """JSON text of a k-object message with ``%d``/``%.6f`` slots for seq, ts and frame.

    Encoding a pydantic model per message would make the sender, not the server, the
    bottleneck on a shared 2-core machine; the server still decodes and validates every
    message in full.
    """
    from rsu.messages import decode, encode

    text = encode(_message(999_999_991, 1_999_999_999.125, k)).decode()
    text = text.replace("%", "%%")
    for old, new in (
        ('"seq":999999991', '"seq":%d'),
        ('"frame":999999991', '"frame":%d'),
        ('"ts":1999999999.125', '"ts":%.6f'),
    ):
        assert old in text, old
        text = text.replace(old, new)
    decode((text % (0, 1_700_000_000.0, 0)).encode())  # the template is a valid message
    return text


def _send(udp_port: int, rate: float, duration: float, k: int, mtu: int) -> dict[str, float]:
    from rsu.messages import split_datagram

    tpl = _payload_template(k)
    msg_rate = rate / k
    n_msgs = int(msg_rate * duration)
    addr = ("127.0.0.1", udp_port)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
    datagrams = 0
    nbytes = 0
    t0 = time.perf_counter()
    wall0 = time.time()
    for seq in range(n_msgs):
        due = t0 + seq / msg_rate
        delay = due - time.perf_counter()
        if delay > 0.002:
            time.sleep(delay)
        payload = (tpl % (seq, wall0 + seq / msg_rate, seq)).encode()
        for chunk in split_datagram(payload, mtu, seq):
            sock.sendto(chunk, addr)
            datagrams += 1
            nbytes += len(chunk)
    elapsed = time.perf_counter() - t0
    sock.close()
    return {
        "messages": n_msgs,
        "records": n_msgs * k,
        "datagrams": datagrams,
        "bytes": nbytes,
        "send_s": elapsed,
    }


def _write_query_hour(archive: Path, rows: int) -> tuple[float, float]:
    """Fill one closed hour (yesterday) of RSU ``bench-query`` with ``rows`` rows."""
    from rsu.messages import ObjectRecord, ObjectsMessage
    from server.archive import ArchiveWriter

    h0 = (int(time.time() // 3600) - 24) * 3600
    writer = ArchiveWriter(archive, close_grace_s=0, idle_close_s=0, fsync=False)
    k = 20
    n = rows // k
    for seq in range(n):
        writer.write_objects(
            ObjectsMessage(
                rsu_id="bench-query",
                seq=seq,
                ts=h0 + seq * 3600 / n,
                frame=seq,
                objects=[
                    ObjectRecord(
                        id=i,
                        cls="car",
                        conf=0.8,
                        x_m=i * 1.5,
                        y_m=seq % 80,
                        lat=47.3769,
                        lon=8.5417,
                        heading_deg=90.0,
                        speed_mps=12.0,
                        length_m=4.5,
                        width_m=1.8,
                        height_m=1.5,
                    )
                    for i in range(k)
                ],
            )
        )
    writer.close()
    return h0, h0 + 3600


def _query(http_port: int, start: float, end: float, fmt: str, layout: str = "rows") -> dict:
    """Page through one hour of ``bench-query``; time until every body is received.

    The pages' cursors come from the ``X-Next-Cursor`` header, so the client does not parse
    JSON inside the timing; the bodies are parsed (and the rows counted) afterwards.
    """
    import json

    import httpx

    params: dict[str, Any] = {
        "rsu_id": "bench-query",
        "start": start,
        "end": end,
        "limit": 10000,
        "format": fmt,
        "layout": layout,
    }
    bodies = []
    with httpx.Client(base_url=f"http://127.0.0.1:{http_port}", timeout=60) as client:
        client.get("/api/v1/healthz")  # connection set up outside the timing
        t0 = time.perf_counter()
        cursor = None
        while True:
            extra = {"cursor": cursor} if cursor else {}
            r = client.get("/api/v1/objects", params={**params, **extra})
            r.raise_for_status()
            bodies.append(r.content)
            cursor = r.headers.get("X-Next-Cursor")
            if not cursor:
                break
        answer_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    rows = 0
    for body in bodies:
        if fmt == "csv":
            rows += body.count(b"\n") - 1
        elif layout == "columns":
            rows += len(json.loads(body)["columns"]["ts"])
        else:
            rows += len(json.loads(body)["rows"])
    parse_s = time.perf_counter() - t1
    return {
        "rows": rows,
        "answer_s": round(answer_s, 3),
        "client_parse_s": round(parse_s, 3),
        "pages": len(bodies),
        "bytes": sum(len(b) for b in bodies),
    }


def run(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="rsu-bench-server-") as tmp:
        archive = Path(tmp) / "archive"
        q_start, q_end = _write_query_hour(archive, args.query_rows)
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(str(archive), child), daemon=True)
        proc.start()
        try:
            ports = parent.recv()
            load_before = os.getloadavg()[0]
            sent = _send(
                ports["udp_port"], args.rate, args.duration, args.objects_per_message, args.mtu
            )
            # Wait for the receiver to drain its socket buffer.
            import httpx

            deadline = time.monotonic() + 60
            received = 0
            base = f"http://127.0.0.1:{ports['http_port']}"
            while time.monotonic() < deadline:
                rsus = httpx.get(base + "/api/v1/rsus", timeout=10).json()["rsus"]
                received = sum(r["records"] for r in rsus if r["rsu_id"] == "bench-udp")
                if received >= sent["records"]:
                    break
                time.sleep(0.2)
            queries = {
                "json_rows": _query(ports["http_port"], q_start, q_end, "json", "rows"),
                "json_columns": _query(ports["http_port"], q_start, q_end, "json", "columns"),
                "csv": _query(ports["http_port"], q_start, q_end, "csv"),
            }
            parent.send("stop")
            counters = parent.recv()
        finally:
            proc.join(timeout=30)
            if proc.is_alive():
                proc.terminate()
        stream = counters["streams"].get("bench-udp/objects", {})
        archived = counters["records"].get("objects", 0)
        result = {
            "duration_s": args.duration,
            "target_rate_records_per_s": args.rate,
            "objects_per_message": args.objects_per_message,
            "mtu": args.mtu,
            "messages_sent": sent["messages"],
            "records_sent": sent["records"],
            "datagrams_sent": sent["datagrams"],
            "send_time_s": round(sent["send_s"], 3),
            "achieved_rate_records_per_s": round(sent["records"] / sent["send_s"], 1),
            "records_archived": archived,
            "records_lost": sent["records"] - archived,
            "sequence_gaps": stream.get("gaps", 0),
            "rejected": counters["rejected"],
            "udp_rcvbuf_bytes": ports["rcvbuf"],
            "query_rows_expected": args.query_rows,
            "query": queries,
            "cpu_count": os.cpu_count(),
            "loadavg_1min_before": round(load_before, 2),
            "loadavg_1min_after": round(os.getloadavg()[0], 2),
            "pass_ingest": archived == sent["records"]
            and sent["records"] / sent["send_s"] >= 20000
            and args.duration >= 60,
            "pass_query": {
                k: v["rows"] == args.query_rows and v["answer_s"] <= 1.0 for k, v in queries.items()
            },
        }
    table = format_table(
        [
            {"metric": "records sent", "value": result["records_sent"]},
            {"metric": "send rate (rec/s)", "value": result["achieved_rate_records_per_s"]},
            {"metric": "records archived", "value": archived},
            {"metric": "records lost", "value": result["records_lost"]},
            {"metric": "sequence gaps", "value": result["sequence_gaps"]},
            *(
                {"metric": f"query 1 h, {v['rows']} rows, {k} (s)", "value": v["answer_s"]}
                for k, v in queries.items()
            ),
            {
                "metric": "load avg before/after",
                "value": f"{result['loadavg_1min_before']}/{result['loadavg_1min_after']}",
            },
        ],
        ["metric", "value"],
    )
    emit(result, table, args.json)
    return 0
