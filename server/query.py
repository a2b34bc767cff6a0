"""Queries over the hourly CSV files, with opaque cursors for paging.

A query names a table (objects or warnings), optional RSU, a ``[start, end)`` time range in
UTC epoch seconds, optional class / kind filter and a lat/lon bounding box. Results come
in archive order: RSU id, then hour, then the order rows were appended (late data sits at
the end of its hour). The cursor records where the next page starts (RSU, hour, byte
offset in that file), so paging through an hour reads each file once.

Rows are turned into JSON text straight from the CSV cells: the writer puts only valid
JSON numbers, ``[A-Za-z0-9_-]`` ids and lowercase class names in them, so no float parsing
is needed except for the filtered columns. This keeps a 100k-row hour well under a second.
"""

from __future__ import annotations

import base64
import binascii
import gzip
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from server.archive import KINDS, OBJECT_COLUMNS, WARNING_COLUMNS, hour_of, hour_parts, list_rsus

MAX_LIMIT = 10_000
MAX_SPAN_S = 31 * 86400.0


class QueryError(ValueError):
    """A query parameter that cannot be used (the API answers 422 with this text)."""


@dataclass(frozen=True)
class Query:
    """One page request. ``bbox`` = (min_lat, min_lon, max_lat, max_lon), degrees."""

    table: str
    start: float
    end: float
    rsu_id: str | None = None
    classes: frozenset[str] | None = None
    bbox: tuple[float, float, float, float] | None = None
    limit: int = 1000
    cursor: str | None = None

    def __post_init__(self) -> None:
        if self.table not in KINDS:
            raise QueryError(f"unknown table {self.table!r}")
        if not self.end > self.start:
            raise QueryError(f"end ({self.end}) must be after start ({self.start})")
        if self.end - self.start > MAX_SPAN_S:
            raise QueryError(f"time range longer than {MAX_SPAN_S / 86400:.0f} days")
        if not 1 <= self.limit <= MAX_LIMIT:
            raise QueryError(f"limit must be within 1..{MAX_LIMIT}, got {self.limit}")
        if self.bbox is not None:
            a, b, c, d = self.bbox
            if not (-90 <= a <= c <= 90 and -180 <= b <= d <= 180):
                raise QueryError(
                    "bbox must be min_lat,min_lon,max_lat,max_lon with min <= max within "
                    "[-90, 90] x [-180, 180]"
                )


@dataclass(frozen=True)
class Page:
    rows_json: list[str]  # JSON texts of one or more comma-joined row objects
    next_cursor: str | None
    raw_lines: list[str] | None = None  # CSV lines, when asked for
    count: int = 0
    columns_json: str | None = None  # column-major layout, when asked for

    def to_json(self) -> str:
        nc = "null" if self.next_cursor is None else json.dumps(self.next_cursor)
        if self.columns_json is not None:
            return f'{{"count":{self.count},"next_cursor":{nc},"columns":{self.columns_json}}}'
        return (
            f'{{"count":{self.count},"next_cursor":{nc},"rows":[' + ",".join(self.rows_json) + "]}"
        )


def encode_cursor(rsu_id: str, hour: int, offset: int) -> str:
    raw = json.dumps([rsu_id, hour, offset], separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_cursor(cursor: str) -> tuple[str, int, int]:
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4))
        rsu_id, hour, offset = json.loads(raw)
    except (binascii.Error, ValueError, TypeError) as exc:
        raise QueryError(f"cursor is not one this server issued ({exc})") from None
    if not (isinstance(rsu_id, str) and isinstance(hour, int) and isinstance(offset, int)):
        raise QueryError("cursor is not one this server issued")
    if offset < 0:
        raise QueryError("cursor has a negative offset")
    return rsu_id, hour, offset


def _template(columns: tuple[str, ...], strings: set[str], lists: set[str]) -> str:
    """A %-format template turning one row's cells into a JSON object text."""
    parts = []
    for col in columns:
        if col in strings:
            parts.append(f'"{col}":"%s"')
        elif col in lists:
            parts.append(f'"{col}":[%s]')
        else:
            parts.append(f'"{col}":%s')
    return "{" + ",".join(parts) + "}"


_OBJECT_TEMPLATE = _template(OBJECT_COLUMNS, {"rsu_id", "class"}, set())
_WARNING_TEMPLATE = _template(WARNING_COLUMNS, {"rsu_id", "kind", "severity"}, {"objects"})
_IDS = WARNING_COLUMNS.index("objects")


def _object_json(c: list[str]) -> str:
    # Empty cells are missing values: JSON null. Text cells are never empty.
    return _OBJECT_TEMPLATE % tuple([x or "null" for x in c])


def _warning_json(c: list[str]) -> str:
    ids = c[_IDS].replace(";", ",")
    cells = [x or "null" for x in c]
    cells[_IDS] = ids
    return _WARNING_TEMPLATE % tuple(cells)


_LAYOUT = {
    "objects": (
        _object_json,
        len(OBJECT_COLUMNS),
        OBJECT_COLUMNS.index("class"),
        OBJECT_COLUMNS.index("lat"),
    ),
    "warnings": (
        _warning_json,
        len(WARNING_COLUMNS),
        WARNING_COLUMNS.index("kind"),
        WARNING_COLUMNS.index("lat"),
    ),
}


def _read_block(path: Path, offset: int, size: int) -> tuple[bytes, int]:
    """Up to ``size`` bytes of complete rows from ``offset`` (past the header when 0).

    Returns ``(rows bytes ending in a newline or empty, their start offset)``. A ``.gz``
    file is decompressed whole (offsets count decompressed bytes).
    """
    if path.suffix == ".gz":
        with gzip.open(path, "rb") as fh:
            data = fh.read()
        if offset == 0:
            offset = data.find(b"\n") + 1
        block = data[offset : offset + size]
    else:
        with open(path, "rb") as fh:
            if offset == 0:
                header = fh.readline()
                offset = len(header)
            fh.seek(offset)
            block = fh.read(size)
    # Never hand out a row being written right now (no newline yet).
    return block[: block.rfind(b"\n") + 1], offset


def _nullify(text: str) -> str:
    """Empty cells of newline-joined rows become ``null`` (C-level string passes only).

    Two passes of ``,,`` because ``str.replace`` does not revisit its own output.
    """
    text = text.replace(",,", ",null,").replace(",,", ",null,").replace(",\n", ",null\n")
    return text + "null" if text.endswith(",") else text


def _rows_bulk(lines: list[str], table: str) -> list[str]:
    """JSON object texts of rows known to be well formed (checked by the caller).

    Object rows are built without a Python-level loop per row: every cell comes from one
    split and fills one %-template repeated once per row (a single C-level format call).
    """
    if not lines:
        return []
    if table == "objects":
        cells = _nullify("\n".join(lines)).replace("\n", ",").split(",")
        return [",".join([_OBJECT_TEMPLATE] * len(lines)) % tuple(cells)]
    return [_warning_json(x.split(",")) for x in lines]


def _columns(lines: list[str], columns: tuple[str, ...], strings: set[str]) -> str:
    """Column-major JSON ``{"col": [values...], ...}`` of rows, built by whole-column joins."""
    flat = ",".join(lines).split(",")
    n = len(columns)
    parts = []
    for i, col in enumerate(columns):
        cells = flat[i::n]
        if col in strings:
            body = '"' + '","'.join(cells) + '"' if cells else ""
        else:
            body = _nullify(",".join(cells)) if cells else ""
            if body.startswith(","):
                body = "null" + body
        parts.append(f'"{col}":[{body}]')
    return "{" + ",".join(parts) + "}"


def hour_file(root: Path, rsu_id: str, hour: int, table: str) -> Path | None:
    date, hh = hour_parts(hour)
    p = root / rsu_id / date / f"{hh}{KINDS[table][0]}"
    if p.exists():
        return p
    gz = p.with_name(p.name + ".gz")
    return gz if gz.exists() else None


def run_query(
    root: Path,
    q: Query,
    *,
    before_read: Callable[[str, range], None] | None = None,
    as_csv: bool = False,
    columnar: bool = False,
) -> Page:
    """Answer one page of ``q`` from the CSV files under ``root``.

    ``before_read(rsu_id, hours)`` is called first so the writer can flush buffered rows.
    """
    to_json, ncols, class_col, lat_col = _LAYOUT[q.table]
    rsus = [q.rsu_id] if q.rsu_id is not None else list_rsus(root)
    h0, h1 = hour_of(q.start), hour_of(q.end - 1e-6)
    hours = range(h0, h1 + 1)
    start_rsu, start_hour, start_off = (None, h0, 0)
    if q.cursor:
        start_rsu, start_hour, start_off = decode_cursor(q.cursor)
        if start_rsu not in rsus or start_hour not in hours:
            raise QueryError("cursor does not belong to this query (same parameters needed)")
    rows: list[str] = []
    lines_out: list[str] = []
    n_rows = 0
    limit = q.limit
    classes = q.classes
    bbox = q.bbox
    started = start_rsu is None
    for rsu_id in rsus:
        if not started:
            if rsu_id != start_rsu:
                continue
            started = True
            first_hour, first_off = start_hour, start_off
        else:
            first_hour, first_off = h0, 0
        if before_read is not None:
            before_read(rsu_id, hours)
        for hour in range(first_hour, h1 + 1):
            path = hour_file(root, rsu_id, hour, q.table)
            if path is None:
                continue
            offset = first_off if hour == first_hour else 0
            # Only the first and last hours need the per-row time test.
            inside = hour * 3600 >= q.start and (hour + 1) * 3600 <= q.end
            simple = inside and classes is None and bbox is None
            while True:
                want = limit - n_rows
                data, pos = _read_block(path, offset, max(want * 160, 1 << 16))
                if not data:
                    break
                lines = data.decode().split("\n")[:-1]
                end_pos = pos + len(data)
                if simple:
                    taken = lines[:want]
                    if len(taken) < len(lines):
                        pos += len("\n".join(taken)) + 1  # ASCII: chars == bytes
                    else:
                        pos = end_pos
                    good = taken
                    if "\n".join(taken).count(",") != (ncols - 1) * len(taken):
                        good = [x for x in taken if x.count(",") == ncols - 1]
                    if as_csv or columnar:
                        lines_out += good
                    else:
                        rows += _rows_bulk(good, q.table)
                    n_rows += len(taken)
                else:
                    for line in lines:
                        pos += len(line) + 1
                        c = line.split(",")
                        if len(c) != ncols:
                            continue
                        if not inside:
                            t = float(c[0])
                            if t < q.start or t >= q.end:
                                continue
                        if classes is not None and c[class_col] not in classes:
                            continue
                        if bbox is not None:
                            la, lo = c[lat_col], c[lat_col + 1]
                            if not la or not lo:
                                continue
                            fla, flo = float(la), float(lo)
                            if not (bbox[0] <= fla <= bbox[2] and bbox[1] <= flo <= bbox[3]):
                                continue
                        if as_csv or columnar:
                            lines_out.append(line)
                        else:
                            rows.append(to_json(c))
                        n_rows += 1
                        if n_rows >= limit:
                            break
                offset = pos
                if n_rows >= limit:
                    more = (
                        pos < end_pos
                        or _has_rows_after(path, pos)
                        or _more_after(root, rsus, rsu_id, hour, h1, q.table)
                    )
                    cursor = encode_cursor(rsu_id, hour, pos) if more else None
                    return _page(q.table, rows, cursor, lines_out, n_rows, as_csv, columnar)
    return _page(q.table, rows, None, lines_out, n_rows, as_csv, columnar)


def _page(
    table: str,
    rows: list[str],
    cursor: str | None,
    lines: list[str],
    n: int,
    as_csv: bool,
    columnar: bool,
) -> Page:
    if columnar:
        cols = KINDS[table][1]
        strings = (
            {"rsu_id", "class"} if table == "objects" else {"rsu_id", "kind", "severity", "objects"}
        )
        return Page([], cursor, None, n, _columns(lines, cols, strings))
    return Page(rows, cursor, lines if as_csv else None, n)


def _has_rows_after(path: Path, pos: int) -> bool:
    data, _ = _read_block(path, pos, 1 << 12)
    return bool(data)


def _more_after(root: Path, rsus: list[str], rsu_id: str, hour: int, h1: int, table: str) -> bool:
    """Whether any later file of the query exists (so a cursor is worth returning)."""
    for h in range(hour + 1, h1 + 1):
        if hour_file(root, rsu_id, h, table) is not None:
            return True
    later = rsus[rsus.index(rsu_id) + 1 :]
    return bool(later)
