"""Load: the back office at twice the benchmark rate (40,000 object records/s over UDP)
must shed load with counters rather than crash; the edge must stay real-time by
dropping frames explicitly (counted) and must never block on a stuck publisher."""

from __future__ import annotations

import re
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from rsu.messages import split_datagram
from rsu.sources import LiveSource
from rsu.transports import PublishQueue

from .conftest import ServerProcess, archive_rows, free_port, objects_msg, wait_until

RATE = 40_000.0  # records/s: 2x the benchmark's 20,000
PER_MESSAGE = 20


def metric(text: str, name: str, labels: str = "") -> float:
    lab = re.escape("{" + labels + "}") if labels else r"(?:\{[^}]*\})?"
    pat = re.escape("rsu_server_" + name) + lab
    total = 0.0
    for m in re.finditer(rf"^{pat} ([0-9.e+-]+)$", text, re.M):
        total += float(m.group(1))
    return total


def blast(port: int, duration_s: float, rate: float = RATE) -> dict:
    """Send objects messages chunked at 1400 B, paced at ``rate`` records/s."""
    msg_rate = rate / PER_MESSAGE
    n = int(msg_rate * duration_s)
    ts0 = time.time() - duration_s - 5.0
    template = objects_msg(0, ts0, PER_MESSAGE).model_dump_json(by_alias=True, exclude_none=True)
    head, tail = template.split('"seq":0', 1)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 8 * 1024 * 1024)
    addr = ("127.0.0.1", port)
    sent = datagrams = 0
    t0 = time.monotonic()
    for seq in range(n):
        due = t0 + seq / msg_rate
        now = time.monotonic()
        if due > now:
            time.sleep(due - now)
        ts = ts0 + seq / msg_rate
        body = (head + f'"seq":{seq}' + tail).replace(f'"ts":{ts0}', f'"ts":{ts:.6f}', 1)
        for chunk in split_datagram(body.encode(), 1400, seq + 1):
            try:
                sock.sendto(chunk, addr)
                datagrams += 1
            except OSError:
                pass  # the sender's own buffer full: counted as not sent
        sent += 1
    elapsed = time.monotonic() - t0
    sock.close()
    return {
        "messages": sent,
        "records": sent * PER_MESSAGE,
        "datagrams": datagrams,
        "send_s": elapsed,
        "rate": sent * PER_MESSAGE / elapsed,
    }


def overload(tmp_path, duration_s: float) -> dict:
    srv = ServerProcess(tmp_path / "archive", free_port(), udp_port=free_port(socket.SOCK_DGRAM))
    srv.start()
    try:
        fig = blast(srv.udp_port, duration_s)
        # the server drains what it took in, then answers as usual
        last = [-1.0]

        def settled() -> bool:
            text = httpx.get(srv.url + "/metrics", timeout=10).text
            rec = metric(text, "records_total")
            done = rec == last[0]
            last[0] = rec
            return done

        wait_until(settled, 60.0, 1.0)
        assert srv.healthy(), "server died under load"
        text = httpx.get(srv.url + "/metrics", timeout=10).text
        health = srv.healthz()
        fig.update(
            stored=metric(text, "records_total"),
            kernel_drops=metric(text, "udp_kernel_drops_total"),
            expired=metric(text, "chunked_messages_total", 'outcome="expired"'),
            evicted=metric(text, "chunked_messages_total", 'outcome="evicted"'),
            datagrams_in=metric(text, "udp_datagrams_total"),
            health=health["status"],
        )
    finally:
        rc = srv.stop()
    fig["rows"] = len(archive_rows(srv.archive))
    fig["exit_code"] = rc
    return fig


def check_overload(fig: dict) -> None:
    assert fig["exit_code"] == 0 and fig["health"] == "ok"
    # what the server says it stored is in the archive, whole rows only
    assert fig["rows"] == fig["stored"]
    lost = fig["records"] - fig["stored"]
    assert lost >= 0
    if lost:  # shed load is accounted for by the counters, not silent
        assert fig["kernel_drops"] > 0 or fig["expired"] + fig["evicted"] > 0
        # every datagram is either received or counted as dropped by the kernel
        assert fig["datagrams_in"] + fig["kernel_drops"] >= 0.99 * fig["datagrams"]


@pytest.mark.network
def test_server_at_twice_the_benchmark_rate_for_5_s_sheds_with_counters(tmp_path) -> None:
    check_overload(overload(tmp_path, 5.0))


@pytest.mark.slow
@pytest.mark.network
def test_server_at_twice_the_benchmark_rate_for_60_s(tmp_path) -> None:
    fig = overload(tmp_path, 60.0)
    check_overload(fig)
    print(f"\n40k rec/s for 60 s: {fig}")


# --- edge ------------------------------------------------------------------------------
class Stuck:
    """A publisher whose network call never returns until released."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.published = 0

    def publish(self, message) -> None:
        self.release.wait(30)
        self.published += 1

    def close(self) -> None:
        self.release.set()


def test_publish_queue_never_blocks_on_a_stuck_publisher() -> None:
    stuck = Stuck()
    q = PublishQueue([stuck], maxsize=64)
    msgs = [objects_msg(s, 1.8e9 + s, 30) for s in range(5000)]
    t = threading.Thread(target=lambda: [q.put(m) for m in msgs], daemon=True)
    t.start()
    t.join(30)
    assert not t.is_alive(), "put() blocked behind a stuck publisher"
    # newest kept, the rest dropped and counted (one is in the stuck publisher's hands)
    assert q.depth == 64
    assert q.stats.dropped == 5000 - 64 - 1
    stuck.release.set()
    assert q.flush(10.0)
    q.close()
    assert stuck.published + q.stats.dropped == 5000


class Camera:
    """A capture delivering frames at ``fps`` (its read blocks like a real camera's)."""

    def __init__(self, fps: float, n: int) -> None:
        self.dt, self.left, self.t = 1.0 / fps, n, time.monotonic()
        self.img = np.zeros((48, 64, 3), np.uint8)

    def isOpened(self) -> bool:
        return True

    def read(self):
        if self.left <= 0:
            return False, None
        self.t += self.dt
        time.sleep(max(0.0, self.t - time.monotonic()))
        self.left -= 1
        return True, self.img

    def get(self, prop: int) -> float:
        return 1.0 / self.dt

    def release(self) -> None:
        pass


def test_a_slow_pipeline_drops_stale_frames_explicitly() -> None:
    # the pipeline is 4x slower than the camera (as with a crowded scene): with
    # latest_only the source hands out the newest frame and counts the skipped ones
    n = 120
    src = LiveSource(
        "rtsp://cam",
        capture_factory=lambda _t: Camera(100.0, n),
        sleep=lambda s: None,
        latest_only=True,
    )
    delivered = 0
    for _frame in src:
        delivered += 1
        time.sleep(0.04)
        if src.stats.frames >= n and delivered > 3:
            break
    src.close()
    st = src.stats
    assert st.stale_dropped > n // 3  # most frames were skipped, and counted
    # every captured frame is either delivered or counted (one may sit in the slot at close)
    assert st.frames - 1 <= delivered + st.stale_dropped <= st.frames
