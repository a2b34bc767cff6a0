"""Tests of the shared message schema: round trips, validation, chunking, HMAC, replay."""

from __future__ import annotations

import json
import random

import cbor2
import pytest

from rsu import messages as m

TS = 1_765_620_000.0  # 2025-12-13T10:00:00Z


def _objects(n: int = 3, seq: int = 7, rsu_id: str = "rsu-1") -> m.ObjectsMessage:
    return m.ObjectsMessage(
        rsu_id=rsu_id,
        seq=seq,
        ts=TS + 0.04,
        frame=1234,
        calib_version=2,
        objects=[
            m.ObjectRecord(
                id=k,
                cls="car" if k % 2 else "truck",
                conf=0.5 + 0.001 * (k % 100),
                x_m=1.25 * k,
                y_m=-3.5 + k,
                lat=47.3769 + 1e-6 * k,
                lon=8.5417,
                heading_deg=359.5,
                speed_mps=13.9,
                accel_mps2=-0.4,
                length_m=4.5,
                width_m=1.8,
                height_m=1.5,
                pos_std_m=0.3,
            )
            for k in range(n)
        ],
    )


def _all_kinds() -> list[m.Message]:
    return [
        _objects(),
        m.ObjectsMessage(rsu_id="a", seq=0, ts=TS, frame=0, objects=[]),
        m.WarningsMessage(
            rsu_id="rsu_2",
            seq=1,
            ts=TS,
            warnings=[
                m.WarningRecord(
                    kind="ttc",
                    severity="critical",
                    objects=[1, 2],
                    ttc_s=1.2,
                    lat=47.0,
                    lon=8.0,
                    valid_until=TS + 2,
                ),
                m.WarningRecord(kind="stopped", severity="info", objects=[5]),
            ],
        ),
        m.CalibrationMessage(
            rsu_id="rsu-1",
            seq=0,
            ts=TS,
            calib_version=3,
            f_px=812.5,
            camera_height_m=7.9,
            tilt_deg=18.0,
            roll_deg=-0.5,
            R=[[1.0, 0, 0], [0, 1, 0], [0, 0, 1]],
            T=[0.0, 0.0, 7.9],
            n_vehicles=12,
            history=[{"n_vehicles": 1, "f_px": 700.0}],
            uncertainty={"f_px": 12.0},
            note="extra fields are kept",
        ),
        m.StatusMessage(rsu_id="rsu-1", seq=9, ts=TS, fps=24.5, uptime_s=3600),
        m.ImageMessage(rsu_id="rsu-1", seq=4, ts=TS, jpeg=b"\xff\xd8\xff\xe0" + bytes(range(256))),
    ]


@pytest.mark.parametrize("fmt", ["json", "cbor"])
def test_round_trip_every_type(fmt: str) -> None:
    for msg in _all_kinds():
        data = m.encode(msg, fmt)
        back = m.decode(data)
        assert back == msg, msg.type
        assert type(back) is type(msg)


def test_json_uses_contract_field_names() -> None:
    doc = json.loads(m.encode(_objects(1)))
    assert set(doc) == {"type", "rsu_id", "seq", "ts", "frame", "calib_version", "objects"}
    assert set(doc["objects"][0]) == {
        "id",
        "class",
        "conf",
        "x_m",
        "y_m",
        "lat",
        "lon",
        "heading_deg",
        "speed_mps",
        "accel_mps2",
        "length_m",
        "width_m",
        "height_m",
        "pos_std_m",
    }
    # CBOR carries the same fields.
    assert cbor2.loads(m.encode(_objects(1), "cbor")) == doc


def test_zenoh_key() -> None:
    assert m.zenoh_key(_objects()) == "rsu/rsu-1/objects"


def _base(**over: object) -> dict:
    doc = json.loads(m.encode(_objects(1)))
    doc.update(over)
    return doc


@pytest.mark.parametrize(
    ("doc", "reason"),
    [
        (_base(rsu_id="bad id!"), "bad_rsu_id"),
        (_base(rsu_id="x" * 65), "bad_rsu_id"),
        (_base(type="nope"), "bad_type"),
        (_base(seq="7"), "bad_value"),
        (_base(seq=True), "bad_value"),
        (_base(seq=-1), "out_of_range"),
        (_base(ts=1.7e12), "out_of_range"),  # milliseconds instead of seconds
        (_base(extra_field=1), "unknown_field"),
        ({k: v for k, v in _base().items() if k != "frame"}, "missing_field"),
        ([1, 2, 3], "not_object"),
    ],
)
def test_invalid_messages_are_rejected_with_reason(doc: object, reason: str) -> None:
    with pytest.raises(m.MessageError) as info:
        m.message_from_obj(doc)
    assert info.value.reason == reason


def test_non_finite_numbers_rejected_in_json_and_cbor() -> None:
    doc = _base()
    doc["objects"][0]["x_m"] = float("nan")
    with pytest.raises(m.MessageError):
        m.decode(cbor2.dumps(doc))
    with pytest.raises(m.MessageError):
        m.decode(json.dumps(doc).encode())  # json.dumps writes a NaN literal
    status = {"type": "status", "rsu_id": "a", "seq": 0, "ts": TS, "load": float("inf")}
    with pytest.raises(m.MessageError):
        m.decode(json.dumps(status).encode())
    with pytest.raises(m.MessageError):
        m.decode(cbor2.dumps(status))


def test_out_of_range_object_fields() -> None:
    for field, value in [("conf", 1.5), ("lat", 91.0), ("heading_deg", -1.0), ("speed_mps", -2)]:
        doc = _base()
        doc["objects"][0][field] = value
        with pytest.raises(m.MessageError) as info:
            m.message_from_obj(doc)
        assert info.value.reason == "out_of_range", field


@pytest.mark.parametrize(
    "payload", [b"", b"   ", b"\x00\x01", b"[1,2]", b"{not json", b"\xbf\xff\xff", b"\xa1\x01\x02"]
)
def test_garbage_payloads_raise_message_error(payload: bytes) -> None:
    with pytest.raises(m.MessageError):
        m.decode(payload)


def test_image_must_be_jpeg() -> None:
    with pytest.raises(m.MessageError):
        m.message_from_obj({"type": "image", "rsu_id": "a", "seq": 0, "ts": TS, "jpeg": b"GIF8"})
    # Standard-alphabet base64 is accepted too.
    doc = {"type": "image", "rsu_id": "a", "seq": 0, "ts": TS, "jpeg": "/9j/4AAQ"}
    assert m.message_from_obj(doc).jpeg == b"\xff\xd8\xff\xe0\x00\x10"


# ---- chunking ----------------------------------------------------------------------------


def test_small_payload_is_not_chunked() -> None:
    data = m.encode(_objects(1))
    assert m.split_datagram(data, 1400, 1) == [data]
    assert m.Reassembler().feed(data) == data


def test_split_and_reassemble_in_order_and_shuffled() -> None:
    payload = m.encode(_objects(60))
    mtu = 500
    chunks = m.split_datagram(payload, mtu, message_id=42)
    assert len(chunks) == -(-len(payload) // (mtu - m.CHUNK_HEADER_SIZE))
    assert all(len(c) <= mtu for c in chunks)
    r = m.Reassembler()
    out = [r.feed(c, "src") for c in chunks]
    assert out[:-1] == [None] * (len(chunks) - 1)
    assert out[-1] == payload

    shuffled = list(chunks)
    random.Random(3).shuffle(shuffled)
    r2 = m.Reassembler()
    results = [x for x in (r2.feed(c, "src") for c in shuffled) if x is not None]
    assert results == [payload]
    assert r2.stats.completed == 1 and r2.pending == 0


def test_interleaved_messages_from_two_sources() -> None:
    a, b = m.encode(_objects(40, rsu_id="a")), m.encode(_objects(40, rsu_id="b"))
    ca, cb = m.split_datagram(a, 300, 1), m.split_datagram(b, 300, 1)  # same message id
    r = m.Reassembler()
    got = []
    for x, y in zip(ca, cb, strict=False):
        got += [r.feed(x, ("10.0.0.1", 1)), r.feed(y, ("10.0.0.2", 1))]
    assert [g for g in got if g is not None] == [a, b]


def test_lost_chunk_expires_and_duplicates_are_ignored() -> None:
    now = [100.0]
    r = m.Reassembler(timeout_s=2.0, clock=lambda: now[0])
    chunks = m.split_datagram(m.encode(_objects(30)), 400, 9)
    for c in chunks[:-1]:
        assert r.feed(c) is None
    assert r.feed(chunks[0]) is None
    assert r.stats.duplicate_chunks == 1
    assert r.pending == 1
    now[0] += 2.5
    assert r.expire() == 1
    assert r.pending == 0 and r.stats.expired == 1
    # The late last chunk alone cannot complete anything.
    assert r.feed(chunks[-1]) is None


def test_bad_chunk_headers() -> None:
    r = m.Reassembler()
    with pytest.raises(m.MessageError):
        r.feed(m.CHUNK_MAGIC + b"\x01\x00")
    with pytest.raises(m.MessageError):
        # index 3 of count 2
        r.feed(m._CHUNK_HEADER.pack(m.CHUNK_MAGIC, 1, 5, 3, 2) + b"xx")
    assert r.stats.bad_chunks == 2


def test_reassembler_bounds_pending_and_size() -> None:
    r = m.Reassembler(max_pending=2, max_message_bytes=1000)
    for mid in range(3):
        r.feed(m.split_datagram(bytes(900), 300, mid)[0])
    assert r.pending == 2 and r.stats.evicted == 1
    chunks = m.split_datagram(bytes(3000), 600, 77)
    with pytest.raises(m.MessageError) as info:
        for c in chunks:
            r.feed(c)
    assert info.value.reason == "oversized"


def test_mtu_too_small() -> None:
    with pytest.raises(m.InputError):
        m.split_datagram(b"x" * 100, 10, 0)


# ---- HMAC and replay ---------------------------------------------------------------------


def test_sign_verify_and_tamper() -> None:
    keys = {"rsu-1": b"secret-1", "rsu-2": b"secret-2"}
    payload = m.encode(_objects())
    env = m.sign(payload, keys["rsu-1"], "rsu-1")
    assert m.verify(env, keys) == ("rsu-1", payload)
    tampered = bytearray(env)
    tampered[-5] ^= 0x01
    with pytest.raises(m.AuthError) as info:
        m.verify(bytes(tampered), keys)
    assert info.value.reason == "bad_tag"
    with pytest.raises(m.AuthError) as info:
        m.verify(m.sign(payload, b"wrong", "rsu-1"), keys)
    assert info.value.reason == "bad_tag"
    with pytest.raises(m.AuthError) as info:
        m.verify(m.sign(payload, b"k", "rsu-9"), keys)
    assert info.value.reason == "unknown_key"
    with pytest.raises(m.AuthError) as info:
        m.verify(payload, keys)
    assert info.value.reason == "unsigned"
    with pytest.raises(m.AuthError):
        m.verify(env[:20], keys)


def test_signed_envelope_survives_chunking() -> None:
    env = m.sign(m.encode(_objects(50)), b"k", "rsu-1")
    r = m.Reassembler()
    out = [r.feed(c) for c in m.split_datagram(env, 512, 3)]
    assert m.verify(out[-1], {"rsu-1": b"k"})[1] == m.encode(_objects(50))


def test_sequence_tracker_gaps_duplicates_out_of_order() -> None:
    t = m.SequenceTracker(window=64)
    s = ("a", "objects")
    assert t.observe(s, 0, TS) == "new"
    assert t.observe(s, 1, TS + 1) == "new"
    assert t.observe(s, 5, TS + 5) == "new"  # 2, 3, 4 missing
    assert t.stats(s).gaps == 3
    assert t.observe(s, 3, TS + 3) == "out_of_order"  # a resend fills one
    assert t.stats(s).gaps == 2
    assert t.observe(s, 3, TS + 3) == "duplicate"
    assert t.observe(s, 5, TS + 5) == "duplicate"
    st = t.stats(s)
    assert (st.received, st.duplicates, st.out_of_order, st.highest) == (4, 2, 1, 5)
    # Streams are independent.
    assert t.observe(("a", "warnings"), 5, TS + 5) == "new"


def test_sequence_tracker_restart_and_stale() -> None:
    t = m.SequenceTracker(window=8)
    s = "x"
    for k in range(100):
        assert t.observe(s, k, TS + k) == "new"
    # Far older than the window with an old ts: cannot be told from a replay.
    assert t.observe(s, 10, TS + 10) == "stale"
    # Sender restarted: seq 0 again, but a newer frame time.
    assert t.observe(s, 0, TS + 200) == "restart"
    assert t.observe(s, 1, TS + 201) == "new"
    assert t.stats(s).restarts == 1
    # Restart inside the window (same numbers, newer ts) is detected too.
    t2 = m.SequenceTracker(window=64)
    for k in range(5):
        t2.observe(s, k, TS + k)
    assert t2.observe(s, 0, TS + 50) == "restart"


def test_replayed_messages_are_never_accepted_twice() -> None:
    """Every replay of an already-accepted (seq, ts) is duplicate or stale, never accepted."""
    rng = random.Random(11)
    t = m.SequenceTracker(window=16)
    sent = [(k, TS + k * 0.1) for k in range(200)]
    accepted: set[tuple[int, float]] = set()
    for seq, ts in sent:
        assert t.observe("s", seq, ts) in ("new", "out_of_order")
        accepted.add((seq, ts))
        if rng.random() < 0.5:
            old = rng.choice(sorted(accepted))
            assert t.observe("s", *old) in ("duplicate", "stale")


def test_sequencer_counts_per_type() -> None:
    s = m.Sequencer()
    assert [s.next("objects"), s.next("objects"), s.next("warnings"), s.next("objects")] == [
        0,
        1,
        0,
        2,
    ]


def test_deeply_nested_and_exotic_cbor_rejected() -> None:
    deep: object = 1
    for _ in range(200):
        deep = [deep]
    status = {"type": "status", "rsu_id": "a", "seq": 0, "ts": TS, "x": deep}
    with pytest.raises(m.MessageError):
        m.decode(cbor2.dumps(status))
    tagged = {"type": "status", "rsu_id": "a", "seq": 0, "ts": TS, "x": cbor2.CBORTag(99, 1)}
    with pytest.raises(m.MessageError):
        m.decode(cbor2.dumps(tagged))
    with pytest.raises(m.MessageError):
        m.decode(cbor2.dumps({1: 2}))
    with pytest.raises(m.MessageError):
        m.decode(json.dumps(status).encode())


def test_to_datagrams_signs_and_splits() -> None:
    msg = _objects(40)
    grams = m.to_datagrams(msg, fmt="cbor", mtu=600, message_id=5, key=b"k")
    assert len(grams) > 1 and all(len(g) <= 600 for g in grams)
    r = m.Reassembler()
    whole = [r.feed(g) for g in grams][-1]
    key_id, payload = m.verify(whole, {"rsu-1": b"k"})
    assert key_id == "rsu-1" and m.decode(payload) == msg
    assert m.to_datagrams(_objects(1)) == [m.encode(_objects(1))]


def test_reassembler_bounds_total_bytes() -> None:
    r = m.Reassembler(max_total_bytes=5000)
    for mid in range(10):  # ten messages, each missing its last chunk
        for c in m.split_datagram(bytes(3000), 1013, mid)[:-1]:
            r.feed(c, "flood")
    assert r._total <= 5000 and r.stats.evicted >= 6
    # A complete message still gets through.
    chunks = m.split_datagram(b"{" + bytes(2000), 1013, 99)
    assert [r.feed(c, "ok") for c in chunks][-1] == b"{" + bytes(2000)


def test_optional_extensions_appear_only_when_set() -> None:
    """box_px / calibrated are optional extensions: absent from the wire unless used."""
    uncal = m.ObjectsMessage(
        rsu_id="a", seq=0, ts=TS, frame=3, objects=[m.ObjectRecord(id=1, cls="car", conf=0.4)]
    )
    doc = json.loads(m.encode(uncal))
    assert "calibrated" not in doc and "box_px" not in doc["objects"][0]
    assert doc["objects"][0]["x_m"] is None  # contract fields always present
    ext = m.message_from_obj(
        {**doc, "calibrated": False, "objects": [{**doc["objects"][0], "box_px": [1, 2, 30, 40]}]}
    )
    assert ext.calibrated is False and ext.objects[0].box_px == [1.0, 2.0, 30.0, 40.0]
    assert m.decode(m.encode(ext, "cbor")) == ext
    with pytest.raises(m.MessageError):
        m.message_from_obj({**doc, "objects": [{**doc["objects"][0], "box_px": [1, 2]}]})
