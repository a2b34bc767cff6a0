"""The validated ingest pipeline: rejections by reason, duplicates, HMAC, replay, fuzzing."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import cbor2
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from rsu import messages as m
from server.archive import ArchiveWriter
from server.ingest.pipeline import Pipeline
from server.ingest.udp import process_datagram
from server.state import LiveState

NOW = 1_765_620_000.0 + 30  # fake wall clock, 10:00:30Z


def make_pipeline(root: Path, **kw: object) -> Pipeline:
    clock = lambda: NOW  # noqa: E731
    writer = ArchiveWriter(root, clock=clock, flush_interval_s=0.0)
    return Pipeline(writer, LiveState(clock), clock=clock, **kw)


def good(seq: int, rsu_id: str = "good", n: int = 2, ts: float | None = None) -> m.ObjectsMessage:
    return m.ObjectsMessage(
        rsu_id=rsu_id,
        seq=seq,
        ts=NOW - 1 + seq * 1e-3 if ts is None else ts,
        frame=seq,
        objects=[m.ObjectRecord(id=k, cls="car", conf=0.8, x_m=k, y_m=seq % 100) for k in range(n)],
    )


def archived(root: Path, rsu_id: str = "good") -> list[dict[str, str]]:
    rows = []
    for p in sorted((root / rsu_id).glob("*/*.csv")):
        if p.name.endswith(".warnings.csv"):
            continue
        with open(p, newline="") as fh:
            rows += list(csv.DictReader(fh))
    return rows


def test_accepts_json_and_cbor_and_archives(tmp_path: Path) -> None:
    p = make_pipeline(tmp_path)
    assert p.handle_payload(m.encode(good(0))).accepted
    assert p.handle_payload(m.encode(good(1), "cbor")).accepted
    p.writer.flush()
    assert [r["seq"] for r in archived(tmp_path)] == ["0", "0", "1", "1"]
    assert p.accepted["objects"] == 2 and p.records["objects"] == 4


def test_duplicates_dropped_gaps_counted(tmp_path: Path) -> None:
    p = make_pipeline(tmp_path)
    for seq in (0, 1, 1, 4, 2, 2):
        p.handle_payload(m.encode(good(seq)))
    p.writer.flush()
    assert [r["seq"] for r in archived(tmp_path)][::2] == ["0", "1", "4", "2"]
    stream = p.counters()["streams"]["good/objects"]
    assert stream["duplicates"] == 2 and stream["gaps"] == 1 and stream["out_of_order"] == 1
    assert p.duplicates == 2


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda d: d.update(rsu_id="../etc"), "bad_rsu_id"),
        (lambda d: d.update(ts=NOW + 3600), "future_ts"),
        (lambda d: d["objects"][0].update(conf="high"), "bad_value"),
        (lambda d: d.update(type="video"), "bad_type"),
        (lambda d: d.update(bogus=1), "unknown_field"),
    ],
)
def test_rejections_are_counted_by_reason(tmp_path: Path, mutate, reason: str) -> None:
    p = make_pipeline(tmp_path)
    doc = json.loads(m.encode(good(0)))
    mutate(doc)
    out = p.handle_payload(json.dumps(doc).encode())
    assert not out.accepted and out.reason == reason
    assert p.rejected[reason] == 1
    assert p.handle_payload(m.encode(good(1))).accepted  # unaffected


def test_oversized_rejected(tmp_path: Path) -> None:
    p = make_pipeline(tmp_path, max_message_bytes=2048)
    assert p.handle_payload(m.encode(good(0, n=40))).reason == "oversized"


def test_images_and_calibration_are_stored(tmp_path: Path) -> None:
    p = make_pipeline(tmp_path)
    img = m.ImageMessage(rsu_id="cam", seq=0, ts=NOW - 5, jpeg=b"\xff\xd8" + b"x" * 5000)
    r = m.Reassembler()
    chunks = m.split_datagram(m.encode(img, "cbor"), 1200, 1)
    outs = [process_datagram(r, p, c, ("127.0.0.1", 9)) for c in chunks]
    assert outs[-1].accepted and all(o is None for o in outs[:-1])
    assert (tmp_path / "cam" / "2025-12-13" / "images" / f"{NOW - 5:.3f}.jpg").read_bytes() == (
        img.jpeg
    )
    cal = m.CalibrationMessage(rsu_id="cam", seq=0, ts=NOW, calib_version=2, f_px=800.0)
    assert p.handle_payload(m.encode(cal)).accepted
    assert p.state.live("cam")["calibration"]["calib_version"] == 2


# ---- HMAC and replay ---------------------------------------------------------------------

KEYS = {"good": b"k-good", "other": b"k-other"}


def test_hmac_required_and_verified(tmp_path: Path) -> None:
    p = make_pipeline(tmp_path, keys=KEYS)
    payload = m.encode(good(0))
    assert p.handle_payload(payload).reason == "unsigned"
    assert p.handle_payload(m.sign(payload, b"wrong", "good")).reason == "bad_tag"
    assert p.handle_payload(m.sign(payload, KEYS["other"], "other")).reason == "key_mismatch"
    assert p.handle_payload(m.sign(payload, b"x", "nobody")).reason == "unknown_key"
    assert p.handle_payload(m.sign(payload, KEYS["good"], "good")).accepted
    assert set(p.rejected) == {"unsigned", "bad_tag", "key_mismatch", "unknown_key"}


def test_replays_rejected(tmp_path: Path) -> None:
    p = make_pipeline(tmp_path, keys=KEYS, replay_window_s=60, sequence_window=16)
    envs = [m.sign(m.encode(good(k)), KEYS["good"], "good") for k in range(40)]
    for e in envs:
        assert p.handle_payload(e).accepted
    # Exact replays of recent and of old (beyond the sequence window) messages.
    assert p.handle_payload(envs[39]).reason == "duplicate"
    assert p.handle_payload(envs[2]).reason == "replay"
    assert p.rejected["replay"] == 2
    # A validly signed message whose ts is outside the window (a recorded old message).
    old = m.sign(m.encode(good(100, ts=NOW - 120)), KEYS["good"], "good")
    assert p.handle_payload(old).reason == "replay_window"
    p.writer.flush()
    assert len(archived(tmp_path)) == 40 * 2


def test_unsigned_allowed_when_not_required(tmp_path: Path) -> None:
    p = make_pipeline(tmp_path, keys=KEYS, require_signed=False)
    assert p.handle_payload(m.encode(good(0))).accepted
    assert p.handle_payload(m.sign(m.encode(good(1)), b"bad", "good")).reason == "bad_tag"


# ---- fuzzing -----------------------------------------------------------------------------

# Text that every encoder can carry (no lone surrogates): the fuzzing targets the server.
_TEXT = st.characters(codec="utf-8")
_BASE = json.loads(m.encode(good(0, rsu_id="mut", n=2)))
_BAD_VALUES = st.one_of(
    st.just(float("nan")),
    st.just(float("inf")),
    st.just("text"),
    st.just(None),
    st.just([1, 2]),
    st.just({"a": 1}),
    st.just(True),
    st.just(-1e300),
)


@st.composite
def invalid_docs(draw: st.DrawFn) -> dict:
    """A copy of a valid message made invalid in one of several definite ways."""
    doc = json.loads(json.dumps(_BASE))
    choice = draw(st.integers(0, 7))
    if choice == 0:
        doc["rsu_id"] = draw(
            st.text(_TEXT, min_size=0, max_size=80).filter(
                lambda s: (
                    not (
                        1 <= len(s) <= 64
                        and all(c.isascii() and (c.isalnum() or c in "_-") for c in s)
                    )
                )
            )
        )
    elif choice == 1:
        doc[draw(st.sampled_from(["seq", "ts", "frame"]))] = draw(_BAD_VALUES)
    elif choice == 2:
        field = draw(st.sampled_from(["conf", "x_m", "y_m", "id", "class"]))
        bad = draw(_BAD_VALUES)
        if field == "class" and bad == "text":
            bad = "Not A Class!"
        if field in ("x_m", "y_m") and bad is None:  # null positions are valid (uncalibrated)
            bad = "text"
        doc["objects"][0][field] = bad
    elif choice == 3:
        del doc[draw(st.sampled_from(["rsu_id", "seq", "ts", "frame", "objects", "type"]))]
    elif choice == 4:
        doc["ts"] = draw(st.floats(NOW + 3600, 1e12))
    elif choice == 5:
        doc["objects"][0]["lat"] = draw(st.floats(90.001, 1e6))
    elif choice == 6:
        doc["type"] = draw(st.text(_TEXT, max_size=10).filter(lambda s: s not in m.MESSAGE_TYPES))
    else:
        doc[draw(st.text(_TEXT, min_size=1, max_size=8).filter(lambda s: s not in _BASE))] = 1
    return doc


def _dump_json(doc: dict) -> bytes:
    return json.dumps(doc, allow_nan=True).encode()


malformed = st.one_of(
    st.binary(max_size=300),
    st.binary(max_size=200).map(lambda b: b"{" + b),
    st.binary(max_size=200).map(lambda b: b"\xa5" + b),
    st.binary(max_size=200).map(lambda b: m.CHUNK_MAGIC + b),
    st.binary(max_size=100).map(lambda b: m.SIGNED_MAGIC + b),
    invalid_docs().map(_dump_json),
    invalid_docs().map(lambda d: cbor2.dumps(d)),
    st.recursive(
        st.none() | st.booleans() | st.floats() | st.integers() | st.text(_TEXT, max_size=10),
        lambda inner: (
            st.lists(inner, max_size=4)
            | st.dictionaries(st.text(_TEXT, max_size=6), inner, max_size=4)
        ),
        max_leaves=12,
    ).map(lambda x: json.dumps(x, allow_nan=True).encode()),
)


# No shrinking phase: shrinking 500-datagram batches takes minutes; the failing batch is
# reported as generated.
@settings(
    max_examples=20,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    phases=(Phase.explicit, Phase.reuse, Phase.generate),
)
@given(batch=st.lists(malformed, min_size=500, max_size=500))
def test_fuzzed_datagrams_never_crash_nor_affect_good_messages(
    tmp_path_factory: pytest.TempPathFactory, batch: list[bytes]
) -> None:
    """20 × 500 = 10,000 malformed datagrams interleaved with good ones (chunked too)."""
    root = tmp_path_factory.mktemp("fuzz")
    p = make_pipeline(root)
    r = m.Reassembler()
    good_seqs = []
    accepted_bad = 0
    for i, bad in enumerate(batch):
        out = process_datagram(r, p, bad, ("10.0.0.1", 1))
        if out is not None and out.accepted:
            accepted_bad += 1
        if i % 25 == 0:
            g = good(len(good_seqs), n=3)
            chunks = m.split_datagram(m.encode(g, "cbor" if i % 50 else "json"), 200, i)
            outs = [process_datagram(r, p, c, ("10.0.0.2", 1)) for c in chunks]
            assert outs[-1] is not None and outs[-1].accepted, outs[-1]
            good_seqs.append(g.seq)
    assert accepted_bad == 0
    assert p.rejected["internal_error"] == 0
    p.writer.flush()
    rows = archived(root)
    assert [int(x["seq"]) for x in rows[::3]] == good_seqs
    assert all(math.isfinite(float(x["x_m"])) for x in rows)


def test_signed_backlog_over_http_is_accepted(tmp_path: Path) -> None:
    """Store-and-forward over token-authenticated HTTP may be older than the window."""
    p = make_pipeline(tmp_path, keys=KEYS, replay_window_s=60)
    old = m.sign(m.encode(good(5, ts=NOW - 7200)), KEYS["good"], "good")
    assert p.handle_payload(old, "udp").reason == "replay_window"
    assert p.handle_payload(old, "http").accepted
    assert p.handle_payload(old, "http").reason == "duplicate"
