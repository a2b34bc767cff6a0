"""Queries over the CSV files: paging across hours and RSUs, layouts, gzip, cursors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.archive import ArchiveWriter
from server.query import Query, QueryError, decode_cursor, encode_cursor, run_query
from tests.server.test_archive import H0, FakeClock, objects_msg


def fill(root: Path, gzip_closed: bool = False) -> None:
    clock = FakeClock(H0)
    w = ArchiveWriter(root, clock=clock, close_grace_s=0, idle_close_s=0, gzip_closed=gzip_closed)
    for rsu in ("a", "b"):
        for h in range(3):
            for s in range(10):
                w.write_objects(objects_msg(H0 + h * 3600 + s * 10, h * 100 + s, n=3, rsu_id=rsu))
    clock.t = H0 + 4 * 3600
    w.tick()
    w.close()


def page_all(root: Path, **kw) -> list[dict]:
    rows, cursor = [], None
    while True:
        page = run_query(root, Query("objects", cursor=cursor, **kw))
        doc = json.loads(page.to_json())
        rows += doc["rows"]
        assert doc["count"] == len(doc["rows"])
        cursor = doc["next_cursor"]
        if cursor is None:
            return rows


@pytest.mark.parametrize("gz", [False, True])
def test_paging_across_hours_and_rsus(tmp_path: Path, gz: bool) -> None:
    fill(tmp_path, gz)
    rows = page_all(tmp_path, start=H0, end=H0 + 3 * 3600, limit=7)
    assert len(rows) == 2 * 3 * 10 * 3
    keys = [(r["rsu_id"], r["seq"], r["id"]) for r in rows]
    assert len(set(keys)) == len(keys)
    assert [k[0] for k in keys] == sorted(k[0] for k in keys)  # RSU a first, then b


def test_time_window_cuts_inside_hours(tmp_path: Path) -> None:
    fill(tmp_path)
    rows = page_all(tmp_path, rsu_id="a", start=H0 + 3600 + 25, end=H0 + 7200 + 15, limit=4)
    seqs = sorted({r["seq"] for r in rows})
    assert seqs == [103, 104, 105, 106, 107, 108, 109, 200, 201]
    assert all(H0 + 3600 + 25 <= r["ts"] < H0 + 7200 + 15 for r in rows)


def test_columns_layout_and_csv_match_rows(tmp_path: Path) -> None:
    fill(tmp_path)
    q = dict(table="objects", rsu_id="b", start=H0, end=H0 + 3600, limit=1000)
    rows = json.loads(run_query(tmp_path, Query(**q)).to_json())["rows"]
    cols = json.loads(run_query(tmp_path, Query(**q), columnar=True).to_json())["columns"]
    assert cols["seq"] == [r["seq"] for r in rows]
    assert cols["class"] == [r["class"] for r in rows]
    assert cols["accel_mps2"] == [None] * len(rows)
    lines = run_query(tmp_path, Query(**q), as_csv=True).raw_lines
    assert [int(x.split(",")[2]) for x in lines] == cols["seq"]


def test_cursor_round_trip_and_tampering(tmp_path: Path) -> None:
    assert decode_cursor(encode_cursor("a", 5, 99)) == ("a", 5, 99)
    for bad in ("%%%", "WzEsMiwzXQ", encode_cursor("a", 1, -5)):
        with pytest.raises(QueryError):
            decode_cursor(bad)
    fill(tmp_path)
    foreign = encode_cursor("zzz", H0 // 3600, 0)
    with pytest.raises(QueryError):
        run_query(tmp_path, Query("objects", start=H0, end=H0 + 3600, rsu_id="a", cursor=foreign))


@pytest.mark.parametrize(
    "kw",
    [
        dict(start=10, end=5),
        dict(start=0, end=1e9),
        dict(start=0, end=1, limit=0),
        dict(start=0, end=1, bbox=(10, 0, 5, 1)),
        dict(start=0, end=1, table="images"),
    ],
)
def test_bad_queries(kw: dict) -> None:
    kw.setdefault("table", "objects")
    with pytest.raises(QueryError):
        Query(**kw)
