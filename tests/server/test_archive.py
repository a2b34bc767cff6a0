"""Archive writer: hourly rotation by the message's ts, late data, manifest, torn rows."""

from __future__ import annotations

import csv
import gzip
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rsu import messages as m
from server.archive import (
    OBJECT_COLUMNS,
    WARNING_COLUMNS,
    ArchiveWriter,
    hour_index,
    hour_parts,
    read_calibrations,
    truncate_torn_tail,
)

H0 = 1_765_620_000 // 3600 * 3600  # 2025-12-13T10:00:00Z, an hour boundary


class FakeClock:
    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def objects_msg(ts: float, seq: int, n: int = 2, rsu_id: str = "rsu-1") -> m.ObjectsMessage:
    return m.ObjectsMessage(
        rsu_id=rsu_id,
        seq=seq,
        ts=ts,
        frame=seq,
        calib_version=1,
        objects=[
            m.ObjectRecord(
                id=k,
                cls="car",
                conf=0.9,
                x_m=k + 0.5,
                y_m=-k,
                lat=47.1 + k * 1e-5,
                lon=8.5,
                heading_deg=90.0,
                speed_mps=10.0,
            )
            for k in range(n)
        ],
    )


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_hour_parts_round_trip() -> None:
    assert hour_parts(H0 // 3600) == ("2025-12-13", "10")
    assert hour_index("2025-12-13", "10") == H0 // 3600


def test_rows_go_to_the_hour_of_their_own_ts_and_hours_close(tmp_path: Path) -> None:
    clock = FakeClock(H0 + 10)
    w = ArchiveWriter(tmp_path, clock=clock, flush_interval_s=0.5, close_grace_s=60, idle_close_s=5)
    w.write_objects(objects_msg(H0 + 5, 0))
    w.write_objects(objects_msg(H0 + 3599.9, 1))
    w.write_objects(objects_msg(H0 + 3600.0, 2))  # first instant of the next hour
    day = tmp_path / "rsu-1" / "2025-12-13"
    f10, f11 = day / "10.csv", day / "11.csv"
    # Batched: nothing on disk before the flush interval has passed.
    assert f10.read_text() == ",".join(OBJECT_COLUMNS) + "\n"
    clock.t += 1.0
    w.tick()
    rows10, rows11 = read_rows(f10), read_rows(f11)
    assert [r["seq"] for r in rows10] == ["0", "0", "1", "1"]
    assert [r["seq"] for r in rows11] == ["2", "2"]
    assert list(rows10[0]) == list(OBJECT_COLUMNS)
    assert float(rows10[0]["x_m"]) == pytest.approx(0.5, abs=1e-3)
    assert rows10[0]["accel_mps2"] == ""  # missing value -> empty cell
    assert w.manifest("rsu-1", "2025-12-13") == {}

    # Hour 10 closes only after its end + grace; hour 11 stays open.
    clock.t = H0 + 3600 + 59
    w.tick()
    assert w.manifest("rsu-1", "2025-12-13") == {}
    clock.t = H0 + 3600 + 61
    w.tick()
    man = w.manifest("rsu-1", "2025-12-13")
    assert set(man) == {"10.csv"}
    assert man["10.csv"]["rows"] == 4
    assert man["10.csv"]["sha256"] == hashlib.sha256(f10.read_bytes()).hexdigest()
    assert f11 in w.open_files and f10 not in w.open_files


def test_late_data_reopens_its_own_hour(tmp_path: Path) -> None:
    clock = FakeClock(H0 + 100)
    w = ArchiveWriter(tmp_path, clock=clock, flush_interval_s=0.1, close_grace_s=30, idle_close_s=5)
    w.write_objects(objects_msg(H0 + 50, 0))
    clock.t = H0 + 3600 + 40
    w.tick()  # closes hour 10
    day = tmp_path / "rsu-1" / "2025-12-13"
    assert w.manifest("rsu-1", "2025-12-13")["10.csv"]["rows"] == 2
    # Two hours later a store-and-forward backlog for 10:xx arrives, and one for 09:xx.
    clock.t = H0 + 3 * 3600
    w.write_objects(objects_msg(H0 + 1800, 1, n=3))
    w.write_objects(objects_msg(H0 - 10, 2, n=1))
    assert "10.csv" not in w.manifest("rsu-1", "2025-12-13")  # no stale checksum
    w.tick()
    clock.t += 1.0
    w.tick()
    assert [r["seq"] for r in read_rows(day / "10.csv")] == ["0", "0", "1", "1", "1"]
    assert [r["seq"] for r in read_rows(day / "09.csv")] == ["2"]
    assert w.stats.late_reopened == 1
    # Idle past hours close again with the new count.
    clock.t += 10
    w.tick()
    man = w.manifest("rsu-1", "2025-12-13")
    assert man["10.csv"]["rows"] == 5 and man["09.csv"]["rows"] == 1
    assert (day / "10.csv").read_text().count(",".join(OBJECT_COLUMNS)) == 1  # one header


def test_shutdown_fsyncs_and_closes_finished_hours(tmp_path: Path) -> None:
    clock = FakeClock(H0 + 3600 + 5)
    w = ArchiveWriter(tmp_path, clock=clock, close_grace_s=600)
    w.write_objects(objects_msg(H0 + 10, 0))  # past hour, still within grace
    w.write_objects(objects_msg(H0 + 3601, 1))  # current hour
    w.close()
    day = tmp_path / "rsu-1" / "2025-12-13"
    assert len(read_rows(day / "10.csv")) == 2 and len(read_rows(day / "11.csv")) == 2
    assert set(w.manifest("rsu-1", "2025-12-13")) == {"10.csv"}
    # A restart within the hour appends to the same file (one header).
    w2 = ArchiveWriter(tmp_path, clock=clock)
    w2.write_objects(objects_msg(H0 + 3602, 2))
    w2.close()
    assert [r["seq"] for r in read_rows(day / "11.csv")] == ["1", "1", "2", "2"]


def test_warnings_calibration_and_images(tmp_path: Path) -> None:
    clock = FakeClock(H0 + 10)
    w = ArchiveWriter(tmp_path, clock=clock, flush_interval_s=0.0)
    w.write_warnings(
        m.WarningsMessage(
            rsu_id="rsu-1",
            seq=0,
            ts=H0 + 1,
            warnings=[
                m.WarningRecord(kind="ttc", severity="critical", objects=[3, 4], ttc_s=1.5),
                m.WarningRecord(kind="stopped", severity="info", objects=[]),
            ],
        )
    )
    cal = m.CalibrationMessage(rsu_id="rsu-1", seq=0, ts=H0, calib_version=4, f_px=900.0)
    w.write_calibration(cal)
    img = w.write_image("rsu-1", H0 + 2.5, b"\xff\xd8jpeg")
    clock.t += 1
    w.tick()
    rows = read_rows(tmp_path / "rsu-1" / "2025-12-13" / "10.warnings.csv")
    assert list(rows[0]) == list(WARNING_COLUMNS)
    assert rows[0]["objects"] == "3;4" and rows[0]["ttc_s"] == "1.500" and rows[1]["objects"] == ""
    assert read_calibrations(tmp_path, "rsu-1")[0]["calib_version"] == 4
    assert img == tmp_path / "rsu-1" / "2025-12-13" / "images" / f"{H0 + 2.5:.3f}.jpg"
    assert img.read_bytes() == b"\xff\xd8jpeg"


def test_gzip_closed_hours_and_late_data_after_gzip(tmp_path: Path) -> None:
    clock = FakeClock(H0 + 10)
    w = ArchiveWriter(tmp_path, clock=clock, close_grace_s=0, idle_close_s=0, gzip_closed=True)
    w.write_objects(objects_msg(H0 + 1, 0))
    clock.t = H0 + 3601
    w.tick()
    day = tmp_path / "rsu-1" / "2025-12-13"
    assert not (day / "10.csv").exists()
    with gzip.open(day / "10.csv.gz", "rt") as fh:
        assert len(list(csv.DictReader(fh))) == 2
    assert w.manifest("rsu-1", "2025-12-13")["10.csv.gz"]["rows"] == 2
    w.write_objects(objects_msg(H0 + 2, 1))
    w.tick()
    with gzip.open(day / "10.csv.gz", "rt") as fh:
        assert [r["seq"] for r in csv.DictReader(fh)] == ["0", "0", "1", "1"]


def test_retention_by_age_and_disk(tmp_path: Path) -> None:
    clock = FakeClock(H0 + 10)
    w = ArchiveWriter(tmp_path, clock=clock, close_grace_s=0, idle_close_s=0, retention_days=2)
    for days_ago in (5, 3, 1, 0):
        w.write_objects(objects_msg(H0 - days_ago * 86400 + 1, days_ago))
    clock.t = H0 + 3601
    w.tick()
    w.apply_retention()
    dates = sorted(p.name for p in (tmp_path / "rsu-1").iterdir())
    assert dates == ["2025-12-12", "2025-12-13"]
    w.max_disk_bytes = 1  # everything closed may go
    w.apply_retention()
    assert sorted(p.name for p in (tmp_path / "rsu-1").iterdir()) == []


def test_truncate_torn_tail(tmp_path: Path) -> None:
    p = tmp_path / "x.csv"
    p.write_bytes(b"h\n1,2\n3,")
    assert truncate_torn_tail(p) == 2
    assert p.read_bytes() == b"h\n1,2\n"
    assert truncate_torn_tail(p) == 0
    p.write_bytes(b"no newline at all")
    truncate_torn_tail(p)
    assert p.read_bytes() == b""


_WRITER_SCRIPT = r"""
import sys, time
sys.path.insert(0, {root!r})
from server.archive import ArchiveWriter
from tests.server.test_archive import objects_msg, H0
w = ArchiveWriter({path!r}, clock=lambda: H0 + 10, flush_interval_s=0.0,
                  max_pending_bytes=1)
seq = 0
while True:
    w.write_objects(objects_msg(H0 + 20, seq, n=50))
    seq += 1
    if seq == 20:
        print("ready", flush=True)
"""


def test_recovery_after_kill_9(tmp_path: Path) -> None:
    """A writer killed with SIGKILL mid-stream, plus a torn tail: restart truncates it."""
    root = str(Path(__file__).resolve().parents[2])
    script = _WRITER_SCRIPT.format(root=root, path=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.2)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    path = tmp_path / "rsu-1" / "2025-12-13" / "10.csv"
    # Whether or not the kill landed mid-row, also tear the tail by hand (a power cut).
    with open(path, "ab") as fh:
        fh.write(b"1765620020.000,rsu-1,99999,99999,3,car,0.9")
    w = ArchiveWriter(tmp_path, clock=FakeClock(H0 + 30))
    assert w.stats.torn_rows_truncated == 1
    data = path.read_bytes()
    assert data.endswith(b"\n")
    rows = read_rows(path)
    assert len(rows) >= 20 * 50
    assert all(len(r) == len(OBJECT_COLUMNS) and None not in r.values() for r in rows)
    assert all(r["seq"] != "99999" for r in rows)
    # Appending after recovery continues cleanly.
    w.write_objects(objects_msg(H0 + 25, 123456, n=1))
    w.close()
    assert read_rows(path)[-1]["seq"] == "123456"


def test_manifest_is_valid_json_after_many_closes(tmp_path: Path) -> None:
    clock = FakeClock(H0)
    w = ArchiveWriter(tmp_path, clock=clock, close_grace_s=0, idle_close_s=0)
    for h in range(5):
        w.write_objects(objects_msg(H0 + h * 3600 + 1, h))
        clock.t = H0 + (h + 1) * 3600
        w.tick()
    doc = json.loads((tmp_path / "rsu-1" / "2025-12-13" / ".manifest").read_text())
    assert sorted(doc["files"]) == ["10.csv", "11.csv", "12.csv", "13.csv", "14.csv"]
    assert all(e["rows"] == 2 for e in doc["files"].values())


def test_uncalibrated_objects_have_empty_positions(tmp_path: Path) -> None:
    w = ArchiveWriter(tmp_path, clock=FakeClock(H0 + 5))
    w.write_objects(
        m.ObjectsMessage(
            rsu_id="rsu-1",
            seq=0,
            ts=H0 + 1,
            frame=0,
            calibrated=False,
            objects=[m.ObjectRecord(id=4, cls="car", conf=0.5, box_px=[1, 2, 3, 4])],
        )
    )
    w.close()
    (row,) = read_rows(tmp_path / "rsu-1" / "2025-12-13" / "10.csv")
    assert (row["id"], row["x_m"], row["y_m"], row["lat"]) == ("4", "", "", "")
