"""Bad input: fuzzed datagrams against the ingest path, corrupt or truncated model files,
invalid configurations. Nothing may crash, every rejection names its reason, and good
messages mixed into the garbage are all archived."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rsu.messages import CHUNK_MAGIC, SIGNED_MAGIC, encode, sign
from server.archive import ArchiveWriter
from server.ingest.pipeline import Pipeline
from server.state import LiveState

from .conftest import archive_rows, make_office, objects_msg, wait_until, warnings_msg

GOOD = "rsu-good"


def seeds(now: float) -> list[bytes]:
    """Valid payloads of every kind, the raw material of the mutations."""
    cal = {
        "type": "calibration",
        "rsu_id": "rsu-x",
        "seq": 1,
        "ts": now - 5,
        "calib_version": 2,
        "f_px": 1000.0,
        "camera_height_m": 7.0,
        "tilt_deg": 15.0,
        "roll_deg": 0.0,
    }
    status = {"type": "status", "rsu_id": "rsu-x", "seq": 1, "ts": now - 5, "camera": "up"}
    out = [
        encode(objects_msg(1, now - 5, 3, "rsu-x")),
        encode(warnings_msg(1, now - 5, "rsu-x")),
        json.dumps(cal).encode(),
        json.dumps(status).encode(),
        encode(objects_msg(2, now - 5, 3, "rsu-x"), "cbor"),
    ]
    out.append(sign(out[0], b"secret", "rsu-x"))
    return out


WEIRD = [
    None,
    True,
    -1,
    2**70,
    -(2**70),
    1e308,
    "NaN",
    "x" * 300,
    [],
    {},
    [[[]]],
    "",
    "../../etc",
    "\u0000",
    1.5,
    1e-300,
]


def mutate(rng: np.random.Generator, base: list[bytes]) -> bytes:
    kind = int(rng.integers(0, 9))
    src = base[int(rng.integers(0, len(base)))]
    if kind == 0:  # random bytes
        return rng.bytes(int(rng.integers(0, 3000)))
    if kind == 1:  # bit flips
        b = bytearray(src)
        for _ in range(int(rng.integers(1, 8))):
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
        return bytes(b)
    if kind == 2:  # truncated
        return src[: int(rng.integers(0, len(src)))]
    if kind == 3:  # a field replaced by something odd
        try:
            doc = json.loads(src)
        except ValueError:
            return src[::-1]
        keys = list(doc)
        doc[keys[int(rng.integers(0, len(keys)))]] = WEIRD[int(rng.integers(0, len(WEIRD)))]
        objs = doc.get("objects")
        if isinstance(objs, list) and objs and isinstance(objs[0], dict):
            o = objs[0]
            ks = list(o)
            o[ks[int(rng.integers(0, len(ks)))]] = WEIRD[int(rng.integers(0, len(WEIRD)))]
        return json.dumps(doc).encode()
    if kind == 4:  # chunk header, random rest
        return CHUNK_MAGIC + rng.bytes(int(rng.integers(0, 64)))
    if kind == 5:  # HMAC envelope header, random rest
        return SIGNED_MAGIC + rng.bytes(int(rng.integers(0, 96)))
    if kind == 6:  # deep nesting
        depth = int(rng.integers(100, 200_000))
        return b"[" * depth + b"]" * int(rng.integers(0, depth))
    if kind == 7:  # NaN / Infinity literals and duplicated keys
        return src.replace(b'"conf":0.9', b'"conf":NaN').replace(b'"seq":1', b'"seq":1,"seq":1e999')
    return b'{"type":"objects",' + rng.bytes(int(rng.integers(0, 200)))


def make_pipeline(root: Path) -> Pipeline:
    writer = ArchiveWriter(root, fsync=False)
    return Pipeline(writer, LiveState(time.time), max_message_bytes=1_000_000)


def check_alive_and_good(pipe: Pipeline, root: Path, n_good: int) -> dict:
    pipe.writer.close()
    c = pipe.counters()
    assert c["rejected"].get("internal_error", 0) == 0, c["rejected"]
    rows = archive_rows(root, GOOD)
    keys = {(int(r[2]), int(r[4])) for r in rows}
    assert len(rows) == len(keys) == n_good * 3
    return c


def test_100k_fuzzed_datagrams_never_crash_the_pipeline(tmp_path) -> None:
    rng = np.random.default_rng(2024)
    now = time.time()
    base = seeds(now)
    pipe = make_pipeline(tmp_path / "a")
    n_good = 0
    for i in range(100_000):
        out = pipe.handle_payload(mutate(rng, base), "udp")
        assert out.reason != "internal_error", out.detail
        if i % 100 == 0:  # a good message now and then: all must land in the archive
            assert pipe.handle_payload(encode(objects_msg(n_good, now - 60, 3, GOOD))).accepted
            n_good += 1
    c = check_alive_and_good(pipe, tmp_path / "a", n_good)
    # garbage rejected (or dropped as a duplicate of an earlier mutant), by named reasons
    assert sum(c["rejected"].values()) + c["duplicates"] > 90_000
    assert all(re.fullmatch(r"[a-z][a-z_]+", r) for r in c["rejected"]), c["rejected"]
    assert {"bad_json", "bad_cbor", "unknown_key"} <= set(c["rejected"])


payloads = st.one_of(
    st.binary(max_size=1500),
    st.text(max_size=300).map(str.encode),
    st.recursive(
        st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
        lambda inner: (
            st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)
        ),
        max_leaves=30,
    ).map(lambda v: json.dumps(v, allow_nan=True).encode()),
    st.fixed_dictionaries(
        {
            "type": st.sampled_from(["objects", "warnings", "calibration", "status", "image", "x"]),
            "rsu_id": st.text(max_size=70),
            "seq": st.integers(),
            "ts": st.floats(),
            "objects": st.lists(
                st.dictionaries(
                    st.sampled_from(
                        ["id", "class", "conf", "x_m", "y_m", "lat", "lon", "speed_mps"]
                    ),
                    st.integers() | st.floats() | st.text(max_size=5),
                ),
                max_size=3,
            ),
        }
    ).map(lambda d: json.dumps(d, allow_nan=True).encode()),
)


def _hypothesis_run(tmp_path: Path, examples: int) -> None:
    pipe = make_pipeline(tmp_path / "h")
    now = time.time()
    counter = {"good": 0, "bad": 0}

    @settings(
        max_examples=examples,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    )
    @given(st.lists(payloads, min_size=5, max_size=20))
    def feed(batch: list[bytes]) -> None:
        for p in batch:
            out = pipe.handle_payload(p, "udp")
            assert out.reason != "internal_error", (p[:200], out.detail)
            counter["bad"] += 1
        ok = pipe.handle_payload(encode(objects_msg(counter["good"], now - 60, 3, GOOD)))
        assert ok.accepted
        counter["good"] += 1

    feed()
    check_alive_and_good(pipe, tmp_path / "h", counter["good"])
    return counter["bad"]


def test_hypothesis_datagrams_against_the_ingest_pipeline(tmp_path) -> None:
    assert _hypothesis_run(tmp_path, examples=100) >= 500


@pytest.mark.slow
def test_more_hypothesis_datagrams_against_the_ingest_pipeline(tmp_path) -> None:
    assert _hypothesis_run(tmp_path, examples=3000) >= 20_000


@pytest.mark.network
def test_garbage_over_real_udp_leaves_the_receiver_alive(tmp_path) -> None:
    office = make_office(tmp_path / "u", udp_port=0)
    office.start()
    try:
        port = office.udp.port
        rng = np.random.default_rng(7)
        base = seeds(time.time())
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(5000):
                d = mutate(rng, base)[:60000]
                s.sendto(d, ("127.0.0.1", port))
                if i % 500 == 0:
                    s.sendto(
                        encode(objects_msg(i // 500, time.time() - 60, 3, GOOD)),
                        ("127.0.0.1", port),
                    )
                if i % 200 == 0:
                    time.sleep(0.005)  # let the receiver breathe on 2 cores
        assert wait_until(lambda: office.pipeline.records.get("objects", 0) >= 30, 10.0)
        assert office.udp._thread.is_alive()
        assert office.pipeline.counters()["rejected"].get("internal_error", 0) == 0
    finally:
        office.stop()
    assert len(archive_rows(tmp_path / "u", GOOD)) == 30


ATHERIS_HARNESS = textwrap.dedent("""
    import sys, time
    import atheris
    with atheris.instrument_imports():
        from rsu.messages import decode
    from server.archive import ArchiveWriter
    from server.ingest.pipeline import Pipeline
    from server.state import LiveState
    pipe = Pipeline(ArchiveWriter(sys.argv[-1], fsync=False), LiveState(time.time))

    def one(data: bytes) -> None:
        out = pipe.handle_payload(data, "udp")
        if out.reason == "internal_error":
            raise RuntimeError(out.detail)

    atheris.Setup(sys.argv[:-1], one)
    atheris.Fuzz()
""")


def _atheris(tmp_path: Path, runs: int) -> None:
    pytest.importorskip("atheris", reason="atheris is not installed (pip install atheris)")
    harness = tmp_path / "fuzz_ingest.py"
    harness.write_text(ATHERIS_HARNESS)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    out = subprocess.run(
        [
            sys.executable,
            str(harness),
            f"-runs={runs}",
            "-max_len=4096",
            "-rss_limit_mb=2048",
            str(tmp_path / "arch"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "Done" in out.stderr


@pytest.mark.slow  # instrumenting the imports alone takes ~10 s on 2 cores
def test_atheris_100k_runs_find_no_crash_in_the_ingest_path(tmp_path) -> None:
    _atheris(tmp_path, 100_000)


# --- corrupt models --------------------------------------------------------------------
def _corrupt_copies(src: Path, tmp_path: Path) -> list[Path]:
    data = src.read_bytes()
    rng = np.random.default_rng(3)
    out = []
    for name, blob in [
        ("empty.onnx", b""),
        ("half.onnx", data[: len(data) // 2]),
        ("head.onnx", data[:100]),
        ("random.onnx", rng.bytes(50_000)),
        ("text.onnx", b"not a model\n"),
    ]:
        p = tmp_path / name
        p.write_bytes(blob)
        out.append(p)
    return out


def test_corrupt_fastestdet_models_give_a_clear_error(tmp_path, shared_data) -> None:
    from rsu.detect.fastestdet import FastestDetDetector
    from rsu.errors import ModelError

    for path in _corrupt_copies(shared_data / "models" / "FastestDet.onnx", tmp_path):
        with pytest.raises(ModelError, match=path.name):
            FastestDetDetector(path)
    with pytest.raises(ModelError, match="not found"):
        FastestDetDetector(tmp_path / "missing.onnx")


def test_corrupt_keypoint_models_give_a_clear_error(tmp_path, shared_data) -> None:
    from keypoints.errors import ModelError
    from keypoints.infer import KeypointPredictor

    src = shared_data / "models" / "FastestDet.onnx"
    for path in _corrupt_copies(src, tmp_path):
        with pytest.raises(ModelError, match=path.name):
            KeypointPredictor(path)
    # a valid ONNX file that is not a keypoint model is refused too
    with pytest.raises(ModelError, match="not a keypoint model"):
        KeypointPredictor(src)
    with pytest.raises(ModelError, match="not found"):
        KeypointPredictor(tmp_path / "missing.onnx")


# --- invalid configs -------------------------------------------------------------------
EDGE_CASES = [
    ({"rsu_id": "bad id!"}, "rsu_id"),
    ({"source": {"uri": ""}}, "source.uri"),
    ({"source": {"backoff_initial_s": -1}}, "source.backoff_initial_s"),
    ({"detector": {"conf_threshold": 2}}, "detector.conf_threshold"),
    ({"udp": {"mtu": 10}}, "udp.mtu"),
    ({"udp": {"targets": [{"host": "127.0.0.1", "port": 70000}]}}, "udp.targets.0.port"),
    ({"calibration": {"mode": "fixed"}}, "calibration.fixed"),
    ({"calibration": {"mode": "guess"}}, "calibration.mode"),
    ({"storage": {"retention_h": -1}}, "storage.retention_h"),
    ({"geo": {"lat": 123}}, "geo.lat"),
    ({"colour": "red"}, "colour"),
    ({"zenoh": {"mode": "router", "typo": 1}}, "zenoh.typo"),
    ({"message_format": "xml"}, "message_format"),
]


@pytest.mark.parametrize(("doc", "field"), EDGE_CASES, ids=[f for _, f in EDGE_CASES])
def test_each_invalid_edge_config_names_its_field(tmp_path, doc, field) -> None:
    import yaml

    from rsu.config import load_config
    from rsu.errors import ConfigError

    p = tmp_path / "rsu.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(p)


SERVER_CASES = [
    ({"udp": {"port": -1}}, "udp.port"),
    ({"http": {"port": 99999}}, "http.port"),
    ({"archive": {"flush_interval_s": 0}}, "archive.flush_interval_s"),
    ({"archive": {"max_disk_bytes": 5}}, "archive.max_disk_bytes"),
    ({"auth": {"hmac_keys": {"bad id!": "k"}}}, "auth.hmac_keys"),
    ({"auth": {"hmac_keys": {"rsu-1": "hex:zz"}}}, "auth.hmac_keys"),
    ({"zenoh": {"mode": "router"}}, "zenoh.mode"),
    ({"limits": {"max_message_bytes": 1}}, "limits.max_message_bytes"),
    ({"archiv": {}}, "archiv"),
]


@pytest.mark.parametrize(("doc", "field"), SERVER_CASES, ids=[f for _, f in SERVER_CASES])
def test_each_invalid_server_config_names_its_field(tmp_path, doc, field) -> None:
    import yaml

    from rsu.errors import ConfigError
    from server.config import load_config

    p = tmp_path / "server.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(p)


def test_broken_yaml_is_named(tmp_path) -> None:
    from rsu.config import load_config
    from rsu.errors import ConfigError

    p = tmp_path / "rsu.yaml"
    p.write_text("source: {uri: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(p)
