"""UDP and Zenoh publishing round trips on 127.0.0.1; nearby queries; the bounded queue."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from rsu.messages import (
    ObjectsMessage,
    Reassembler,
    WarningsMessage,
    decode,
    verify,
)
from rsu.transports import (
    PublishQueue,
    Signer,
    UdpPublisher,
    nearby,
    parse_nearby_parameters,
    zenoh_config,
)

BASE_LAT, BASE_LON = 48.137, 11.575


def objects_message(n: int, seq: int = 0) -> ObjectsMessage:
    objs = [
        {"id": i, "class": "car", "conf": 0.9, "x_m": float(i), "y_m": 20.0,
         "lat": BASE_LAT + i * 1e-4, "lon": BASE_LON, "speed_mps": 10.0}
        for i in range(n)
    ]
    return ObjectsMessage.model_validate(
        {"type": "objects", "rsu_id": "rsu-1", "seq": seq, "ts": 1.7e9, "frame": seq,
         "objects": objs}
    )


def udp_receiver():
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    return sock


@pytest.mark.network
def test_udp_round_trip_with_chunking_and_hmac() -> None:
    rx = udp_receiver()
    key = b"0123456789abcdef0123456789abcdef"
    pub = UdpPublisher([("127.0.0.1", rx.getsockname()[1])],
                       signer=Signer(key=key, key_id="k1"), mtu=512)
    big = objects_message(60)  # ~8 kB of JSON: many chunks
    small = objects_message(1, seq=1)
    pub.publish(big)
    pub.publish(small)
    reasm = Reassembler()
    got = []
    try:
        while len(got) < 2:
            data, addr = rx.recvfrom(65535)
            whole = reasm.feed(data, addr) if Reassembler.is_chunk(data) else data
            if whole is not None:
                key_id, payload = verify(whole, {"k1": key})
                assert key_id == "k1"
                got.append(decode(payload))
    finally:
        rx.close()
        pub.close()
    assert got[0] == big and got[1] == small
    assert pub.send_errors == 0


def test_publish_queue_never_blocks_and_drops_oldest() -> None:
    gate = threading.Event()
    seen = []

    class Slow:
        def publish(self, m):
            gate.wait(5)
            seen.append(m.seq)

        def close(self):
            pass

    q = PublishQueue([Slow()], maxsize=4)
    t0 = time.monotonic()
    for i in range(20):
        q.put(objects_message(1, seq=i))
    assert time.monotonic() - t0 < 1.0  # put did not wait for the slow publisher
    gate.set()
    assert q.flush(5.0)
    q.close()
    assert q.stats.dropped >= 15
    assert seen[-1] == 19  # the newest message always goes out
    assert len(seen) + q.stats.dropped == 20


def test_publish_queue_isolates_broken_publisher() -> None:
    got = []

    class Broken:
        def publish(self, m):
            raise OSError("network down")

        def close(self):
            pass

    class Good:
        def publish(self, m):
            got.append(m.seq)

        def close(self):
            pass

    q = PublishQueue([Broken(), Good()])
    for i in range(3):
        q.put(objects_message(1, seq=i))
    assert q.flush(5.0)
    q.close()
    assert got == [0, 1, 2] and q.stats.errors == 3


def test_publish_queue_reports_when_a_message_left() -> None:
    sent_at: list[float] = []
    order: list[str] = []

    class Recorder:
        def publish(self, m):
            time.sleep(0.02)
            order.append(f"published {m.seq}")

        def close(self):
            pass

    def boom(t: float) -> None:
        raise RuntimeError("bookkeeping bug")

    q = PublishQueue([Recorder()])
    t_put = time.perf_counter()
    q.put(objects_message(1, seq=0), lambda t: (sent_at.append(t), order.append("sent 0")))
    q.put(objects_message(1, seq=1), boom)  # a failing callback does not stop the queue
    q.put(objects_message(1, seq=2))
    assert q.flush(5.0)
    q.close()
    assert order == ["published 0", "sent 0", "published 1", "published 2"]
    assert len(sent_at) == 1 and sent_at[0] - t_put >= 0.02  # after the publisher had it
    assert q.stats.published == 3 and q.stats.errors == 0


def test_nearby_filters_by_distance() -> None:
    objs = objects_message(10)  # 11 m apart in latitude
    warns = WarningsMessage.model_validate(
        {"type": "warnings", "rsu_id": "rsu-1", "seq": 0, "ts": 1.7e9,
         "warnings": [{"kind": "ttc", "severity": "warning", "objects": [1, 2], "ttc_s": 2.0},
                      {"kind": "ttc", "severity": "warning", "objects": [8, 9], "ttc_s": 2.0}]}
    )
    o, w = nearby(objs, warns, BASE_LAT, BASE_LON, 30.0)
    assert [x.id for x in o.objects] == [0, 1, 2]
    assert [x.objects for x in w.warnings] == [[1, 2]]
    assert parse_nearby_parameters("lat=1.5;lon=2;radius=50") == (1.5, 2.0, 50.0)
    with pytest.raises(ValueError, match="lat"):
        parse_nearby_parameters("lon=2")


@pytest.mark.network
def test_zenoh_publish_and_nearby_query_on_loopback() -> None:
    zenoh = pytest.importorskip("zenoh")
    from rsu.transports import ZenohPublisher

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    latest = (objects_message(5), None)
    pub = ZenohPublisher("rsu-1", zenoh_config("peer", listen=[endpoint]), latest=lambda: latest)
    sub_session = zenoh.open(zenoh_config("peer", connect=[endpoint]))
    got = []
    ready = threading.Event()

    def on_sample(sample):
        got.append(decode(sample.payload.to_bytes()))
        ready.set()

    sub = sub_session.declare_subscriber("rsu/*/objects", on_sample)
    try:
        deadline = time.monotonic() + 10
        while not ready.is_set() and time.monotonic() < deadline:
            pub.publish(objects_message(2))
            ready.wait(0.2)
        assert got and got[0].rsu_id == "rsu-1" and len(got[0].objects) == 2
        replies = list(
            sub_session.get(f"rsu/rsu-1/nearby?lat={BASE_LAT};lon={BASE_LON};radius=15",
                            timeout=5.0)
        )
        ok = [r.ok for r in replies if r.ok is not None]
        assert ok, "no reply to the nearby query"
        answer = json.loads(ok[0].payload.to_bytes())
        assert [o["id"] for o in answer["objects"]] == [0, 1]
    finally:
        sub.undeclare()
        sub_session.close()
        pub.close()
