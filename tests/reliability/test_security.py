"""Security: forged and replayed messages are rejected, writes need a token, archive
downloads cannot escape the archive, and Zenoh runs over TLS with self-signed
certificates on 127.0.0.1 (certificates made with the openssl CLI in tmp_path)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from rsu.messages import encode, sign
from server.archive import ArchiveWriter
from server.ingest.pipeline import Pipeline
from server.state import LiveState

from .conftest import RSU, TOKEN, archive_rows, free_port, make_office, objects_msg, wait_until

KEY = b"k" * 32


def pipeline(tmp_path: Path, clock=time.time) -> Pipeline:
    return Pipeline(
        ArchiveWriter(tmp_path / "a", fsync=False),
        LiveState(clock),
        keys={RSU: KEY, "rsu-other": b"o" * 32},
        replay_window_s=300.0,
        clock=clock,
    )


def test_forged_tampered_and_unsigned_messages_are_rejected(tmp_path) -> None:
    p = pipeline(tmp_path)
    now = time.time()
    good = sign(encode(objects_msg(1, now, 2)), KEY, RSU)
    assert p.handle_payload(good).accepted
    cases = {
        "bad_tag": sign(encode(objects_msg(2, now, 2)), b"guessed-key", RSU),
        "key_mismatch": sign(encode(objects_msg(3, now, 2)), b"o" * 32, "rsu-other"),
        "unknown_key": sign(encode(objects_msg(4, now, 2)), KEY, "rsu-nobody"),
        "unsigned": encode(objects_msg(5, now, 2)),
    }
    tampered = bytearray(sign(encode(objects_msg(6, now, 2)), KEY, RSU))
    i = tampered.index(b'"x_m":1.0') + 6
    tampered[i] = ord("9")  # move an object: the tag no longer matches
    cases["bad_tag_tampered"] = bytes(tampered)
    for reason, payload in cases.items():
        out = p.handle_payload(payload, "udp")
        assert not out.accepted and out.reason == reason.split("_tampered")[0], reason
    assert p.counters()["rejected"]["bad_tag"] == 2


def test_replayed_messages_are_rejected(tmp_path) -> None:
    t = {"now": 1.8e9}
    p = pipeline(tmp_path, clock=lambda: t["now"])
    msgs = [sign(encode(objects_msg(s, 1.8e9 + s * 0.1, 1)), KEY, RSU) for s in range(10)]
    for m in msgs:
        assert p.handle_payload(m, "udp").accepted
    for m in msgs[3:6]:  # an attacker replays captured datagrams
        out = p.handle_payload(m, "udp")
        assert not out.accepted and out.reason == "duplicate"
    t["now"] += 3600.0  # much later: outside the replay window even if out of the ring
    out = p.handle_payload(msgs[0], "zenoh")
    assert not out.accepted and out.reason == "replay_window"
    c = p.counters()["rejected"]
    assert c["replay"] == 3 and c["replay_window"] == 1
    p.writer.close()
    assert len(archive_rows(tmp_path / "a")) == 10  # stored once each


@pytest.mark.network
def test_writes_need_a_token(tmp_path) -> None:
    bo = make_office(tmp_path / "a")
    bo.start()
    port = bo.start_http()
    url = f"http://127.0.0.1:{port}/api/v1"
    body = encode(objects_msg(1, time.time() - 10, 1))
    try:
        assert httpx.post(url + "/ingest", content=body).status_code == 401
        bad = {"Authorization": "Bearer wrong"}
        assert httpx.post(url + "/ingest", content=body, headers=bad).status_code == 401
        assert httpx.post(url + "/archive/retention").status_code == 401
        assert (
            httpx.post(
                url + f"/images/{RSU}", params={"ts": time.time() - 1}, content=b"\xff\xd8xx"
            ).status_code
            == 401
        )
        ok = {"Authorization": f"Bearer {TOKEN}"}
        assert httpx.post(url + "/ingest", content=body, headers=ok).status_code == 200
    finally:
        bo.stop()
    # a server configured without any write token refuses every HTTP write
    bo = make_office(tmp_path / "b", auth={"write_tokens": []})
    bo.start()
    port = bo.start_http()
    try:
        r = httpx.post(
            f"http://127.0.0.1:{port}/api/v1/ingest",
            content=body,
            headers={"Authorization": f"Bearer {TOKEN}"},
        )
        assert r.status_code == 403
    finally:
        bo.stop()


TRAVERSALS = [
    "/api/v1/archive/..%2F..%2F..%2Fetc/passwd/x",
    "/api/v1/archive/rsu-rel/2026-01-01/..%2F..%2F..%2F..%2Fetc%2Fpasswd",
    "/api/v1/archive/rsu-rel/2026-01-01/%2Fetc%2Fpasswd",
    "/api/v1/archive/rsu-rel/..%2F2026-01-01/00.csv",
    "/api/v1/archive/rsu-rel/2026-01-01/images/..%2F..%2F..%2Fsecret.txt",
    "/api/v1/archive/rsu-rel/2026-01-01/00.csv%00.txt",
    "/api/v1/archive/rsu-rel/2026-01-01/01.csv",  # a symlink to a file outside
    "/api/v1/archive/rsu-rel/2026-01-01/images/1.000.jpg",  # a symlink too
    "/api/v1/archive/..%5C..%5Csecret.txt/2026-01-01/00.csv",
    "/api/v1/archive/rsu-rel/2026-01-01/....%2F%2F00.csv",
]


@pytest.mark.network
def test_archive_downloads_cannot_escape_the_archive(tmp_path) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP SECRET\n")
    day = tmp_path / "a" / RSU / "2026-01-01"
    (day / "images").mkdir(parents=True)
    (day / "00.csv").write_text("ts,rsu_id\n")
    os.symlink(secret, day / "01.csv")
    os.symlink(secret, day / "images" / "1.000.jpg")
    bo = make_office(tmp_path / "a")
    bo.start()
    port = bo.start_http()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{port}") as c:
            assert c.get(f"/api/v1/archive/{RSU}/2026-01-01/00.csv").status_code == 200
            for path in TRAVERSALS:
                r = c.get(path)
                assert r.status_code in (404, 422), (path, r.status_code)
                assert "TOP SECRET" not in r.text and "root:" not in r.text, path
            # raw, un-normalised dot segments sent as-is on the wire
            with socket.create_connection(("127.0.0.1", port)) as s:
                s.sendall(
                    b"GET /api/v1/archive/rsu-rel/2026-01-01/../../../secret.txt "
                    b"HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
                )
                raw = b""
                while chunk := s.recv(65536):
                    raw += chunk
            assert b"TOP SECRET" not in raw and raw.split(b" ")[1] in (b"404", b"422")
    finally:
        bo.stop()


# --- Zenoh over TLS ---------------------------------------------------------------------
def make_certs(d: Path) -> dict[str, str]:
    """A throw-away CA and a server/client certificate for 127.0.0.1 / localhost."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl CLI not available to make test certificates")
    run = lambda *a: subprocess.run(a, cwd=d, check=True, capture_output=True)  # noqa: E731
    run(
        "openssl",
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=rsu-test-ca",
    )
    run(
        "openssl",
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "srv.key",
        "-out",
        "srv.csr",
        "-subj",
        "/CN=localhost",
    )
    (d / "ext.cnf").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\n"
        "basicConstraints=CA:FALSE\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
    )
    run(
        "openssl",
        "x509",
        "-req",
        "-in",
        "srv.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "srv.pem",
        "-days",
        "2",
        "-extfile",
        "ext.cnf",
    )
    return {"ca": str(d / "ca.pem"), "cert": str(d / "srv.pem"), "key": str(d / "srv.key")}


@pytest.mark.network
def test_zenoh_over_tls_with_self_signed_certificates(tmp_path) -> None:
    pytest.importorskip("zenoh")
    from rsu.transports import ZenohPublisher, zenoh_config
    from server.ingest.zenoh_sub import ZenohSubscriber

    certs = make_certs(tmp_path)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    bo = make_office(tmp_path / "a")
    bo.start()
    # the back office's subscriber, listening on TLS only
    sub = ZenohSubscriber(
        bo.pipeline,
        mode="peer",
        listen=[endpoint],
        tls={
            "listen_certificate": certs["cert"],
            "listen_private_key": certs["key"],
            "root_ca_certificate": certs["ca"],
        },
    ).start()

    def edge(trust: bool) -> ZenohPublisher:
        doc = (
            {"transport": {"link": {"tls": {"root_ca_certificate": certs["ca"]}}}} if trust else {}
        )
        path = tmp_path / f"edge-{trust}.json5"
        path.write_text(json.dumps(doc))
        return ZenohPublisher(RSU, zenoh_config("peer", connect=[endpoint], config_file=str(path)))

    try:
        untrusting = edge(trust=False)  # no CA: the TLS handshake must fail
        time.sleep(1.0)
        for s in range(5):
            untrusting.publish(objects_msg(s, time.time() - 1, 1))
        time.sleep(1.0)
        untrusting.close()
        assert bo.pipeline.records.get("objects", 0) == 0
        pub = edge(trust=True)
        seq = 100

        # publish until the session is up, then a few more
        def delivered() -> bool:
            nonlocal seq
            pub.publish(objects_msg(seq, time.time() - 1, 1))
            seq += 1
            return bo.pipeline.records.get("objects", 0) >= 3

        assert wait_until(delivered, 15.0, 0.2), "nothing arrived over TLS"
        pub.close()
    finally:
        sub.stop()
        bo.stop()
