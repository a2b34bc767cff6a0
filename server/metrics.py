"""Prometheus text exposition (format 0.0.4) of the server's counters, by hand: a handful
of counters and gauges does not justify a client library."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from server.service import BackOffice

PREFIX = "rsu_server"


def _esc(value: str) -> str:
    return value.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


class _Out:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def metric(
        self, name: str, kind: str, help_: str, samples: list[tuple[dict[str, str], float]]
    ) -> None:
        full = f"{PREFIX}_{name}"
        self.lines.append(f"# HELP {full} {help_}")
        self.lines.append(f"# TYPE {full} {kind}")
        for labels, value in samples:
            lab = ",".join(f'{k}="{_esc(v)}"' for k, v in sorted(labels.items()))
            self.lines.append(f"{full}{{{lab}}} {value}" if lab else f"{full} {value}")


def render(bo: BackOffice) -> str:
    """The whole /metrics document."""
    c = bo.pipeline.counters()
    o = _Out()
    o.metric(
        "messages_accepted_total",
        "counter",
        "messages accepted, by type",
        [({"type": k}, v) for k, v in sorted(c["accepted"].items())],
    )
    o.metric(
        "messages_by_transport_total",
        "counter",
        "messages accepted, by transport",
        [({"transport": k}, v) for k, v in sorted(c["by_transport"].items())],
    )
    o.metric(
        "records_total",
        "counter",
        "archived rows, by table",
        [({"table": k}, v) for k, v in sorted(c["records"].items())],
    )
    o.metric(
        "messages_rejected_total",
        "counter",
        "messages rejected, by reason",
        [({"reason": k}, v) for k, v in sorted(c["rejected"].items())],
    )
    o.metric("duplicates_total", "counter", "duplicate messages dropped", [({}, c["duplicates"])])
    for field in ("gaps", "duplicates", "out_of_order", "restarts"):
        o.metric(
            f"sequence_{field}",
            "gauge",
            f"sequence {field.replace('_', ' ')} per stream",
            [
                ({"rsu_id": k.split("/")[0], "type": k.split("/")[1]}, s[field])
                for k, s in sorted(c["streams"].items())
            ],
        )
    if bo.udp is not None:
        u, r = bo.udp.stats, bo.udp.reassembler.stats
        o.metric("udp_datagrams_total", "counter", "UDP datagrams received", [({}, u.datagrams)])
        o.metric("udp_bytes_total", "counter", "UDP bytes received", [({}, u.bytes)])
        o.metric(
            "udp_rcvbuf_bytes", "gauge", "UDP socket receive buffer", [({}, bo.udp.rcvbuf_bytes)]
        )
        drops = bo.udp.kernel_drops()
        if drops is not None:
            o.metric(
                "udp_kernel_drops_total",
                "counter",
                "datagrams dropped by the kernel: receive buffer full (load shed)",
                [({}, drops)],
            )
        o.metric("chunks_total", "counter", "chunk datagrams received", [({}, r.chunks)])
        o.metric(
            "chunked_messages_total",
            "counter",
            "chunked messages, by outcome",
            [
                ({"outcome": "completed"}, r.completed),
                ({"outcome": "expired"}, r.expired),
                ({"outcome": "evicted"}, r.evicted),
                ({"outcome": "oversized"}, r.oversized),
            ],
        )
    if bo.zenoh is not None:
        o.metric(
            "zenoh_samples_total", "counter", "Zenoh samples received", [({}, bo.zenoh.samples)]
        )
    w = bo.writer.stats
    o.metric(
        "archive_bytes_written_total",
        "counter",
        "bytes written to hour files",
        [({}, w.bytes_written)],
    )
    o.metric("archive_files_closed_total", "counter", "hour files closed", [({}, w.files_closed)])
    o.metric(
        "archive_late_reopened_total",
        "counter",
        "closed hours reopened by late data",
        [({}, w.late_reopened)],
    )
    o.metric(
        "archive_torn_rows_truncated_total",
        "counter",
        "torn rows cut at start",
        [({}, w.torn_rows_truncated)],
    )
    o.metric("archive_images_total", "counter", "images stored", [({}, w.images_written)])
    o.metric(
        "archive_write_errors_total", "counter", "archive write errors", [({}, w.write_errors)]
    )
    o.metric("archive_open_files", "gauge", "hour files open", [({}, len(bo.writer.open_files))])
    now = bo.clock()
    ages = []
    for rsu_id in bo.state.rsu_ids():
        snap = bo.state.snapshot(rsu_id)
        if snap and snap["last_seen"] is not None:
            ages.append(({"rsu_id": rsu_id}, round(now - snap["last_seen"], 3)))
    o.metric("rsu_last_seen_age_seconds", "gauge", "seconds since an RSU's last message", ages)
    o.metric(
        "uptime_seconds", "gauge", "seconds since start", [({}, round(now - bo.started_at, 3))]
    )
    return "\n".join(o.lines) + "\n"
