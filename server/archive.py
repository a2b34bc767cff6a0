"""The hourly CSV archive (DESIGN.md "Archive (contract)").

Layout under the archive root::

    <rsu_id>/<YYYY-MM-DD>/<HH>.csv            objects, one row per object (contract columns)
    <rsu_id>/<YYYY-MM-DD>/<HH>.warnings.csv   warnings, one row per warning
    <rsu_id>/<YYYY-MM-DD>/images/<ts>.jpg     snapshots, ts = epoch seconds with 3 decimals
    <rsu_id>/<YYYY-MM-DD>/.manifest           JSON: rows and sha256 of each closed hour file
    <rsu_id>/calibration.jsonl                every calibration message, one JSON per line

Rows go to the UTC hour of the message's own ``ts``, so late data lands in its own hour.
One writer (this class) owns every file; rows are buffered and written at least every
``flush_interval_s``; a file is fsynced and entered in the manifest when its hour closes
(``close_grace_s`` after the hour ends, by the injectable ``clock``) and at shutdown. Every
write ends with a newline, so a crash can only leave a partial *last* line, which
:meth:`ArchiveWriter.recover` (run at start) truncates.
"""

from __future__ import annotations

import gzip
import hashlib
import json
import logging
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from rsu.messages import CalibrationMessage, ObjectsMessage, WarningsMessage

log = logging.getLogger(__name__)

OBJECT_COLUMNS: tuple[str, ...] = (
    "ts",
    "rsu_id",
    "seq",
    "frame",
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
)
#: Warnings file columns; ``objects`` holds the involved ids joined by ``;``.
WARNING_COLUMNS: tuple[str, ...] = (
    "ts",
    "rsu_id",
    "seq",
    "kind",
    "severity",
    "objects",
    "ttc_s",
    "pet_s",
    "lat",
    "lon",
    "valid_until",
)
KINDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "objects": (".csv", OBJECT_COLUMNS),
    "warnings": (".warnings.csv", WARNING_COLUMNS),
}
MANIFEST = ".manifest"
CALIBRATION_FILE = "calibration.jsonl"
DATE_RE = re.compile(r"^\d{4}-\d{2}-\d{2}$")
HOUR_FILE_RE = re.compile(r"^([01]\d|2[0-3])(\.warnings)?\.csv(\.gz)?$")


class ArchiveError(OSError):
    """The archive cannot be written (disk full, permissions); the message names the file."""


def hour_of(ts: float) -> int:
    """Index of the UTC hour holding ``ts`` (hours since the epoch)."""
    return int(ts // 3600)


def hour_parts(hour: int) -> tuple[str, str]:
    """``(YYYY-MM-DD, HH)`` of an hour index."""
    t = time.gmtime(hour * 3600)
    return f"{t.tm_year:04d}-{t.tm_mon:02d}-{t.tm_mday:02d}", f"{t.tm_hour:02d}"


def hour_index(date: str, hh: str) -> int:
    """Inverse of :func:`hour_parts`."""
    import calendar

    y, mo, d = (int(x) for x in date.split("-"))
    return calendar.timegm((y, mo, d, int(hh), 0, 0, 0, 0, 0)) // 3600


def _num(value: float | None, fmt: str) -> str:
    return "" if value is None else format(value, fmt)


def object_rows(msg: ObjectsMessage) -> str:
    """CSV text (newline-terminated rows) of an objects message, contract column order.

    Numbers are written with fixed decimals (ts ms, positions mm, lat/lon 1e-7 deg, ~1 cm)
    so that every cell is also a valid JSON number; missing values are empty cells.
    """
    head = f"{msg.ts:.3f},{msg.rsu_id},{msg.seq},{msg.frame},"
    out = []
    full = _FULL_ROW
    for o in msg.objects:
        x, y, lat, lon = o.x_m, o.y_m, o.lat, o.lon
        hd, sp, ac = o.heading_deg, o.speed_mps, o.accel_mps2
        ln, wd, ht = o.length_m, o.width_m, o.height_m
        if (
            x is None
            or y is None
            or lat is None
            or lon is None
            or hd is None
            or sp is None
            or ac is None
            or ln is None
            or wd is None
            or ht is None
        ):
            out.append(
                f"{head}{o.id},{o.cls},{o.conf:.3f},{_num(x, '.3f')},{_num(y, '.3f')},"
                f"{_num(lat, '.7f')},{_num(lon, '.7f')},{_num(hd, '.2f')},{_num(sp, '.3f')},"
                f"{_num(ac, '.3f')},{_num(ln, '.2f')},{_num(wd, '.2f')},{_num(ht, '.2f')}\n"
            )
        else:
            # Every value present (the usual case): one %-format call per row, the fastest
            # way CPython has to print 13 numbers (ingest hot path).
            out.append(full % (head, o.id, o.cls, o.conf, x, y, lat, lon, hd, sp, ac, ln, wd, ht))
    return "".join(out)


_FULL_ROW = "%s%d,%s,%.3f,%.3f,%.3f,%.7f,%.7f,%.2f,%.3f,%.3f,%.2f,%.2f,%.2f\n"


def warning_rows(msg: WarningsMessage) -> str:
    """CSV text of a warnings message (:data:`WARNING_COLUMNS`)."""
    head = f"{msg.ts:.3f},{msg.rsu_id},{msg.seq},"
    out = []
    for w in msg.warnings:
        ids = ";".join(str(i) for i in w.objects)
        out.append(
            f"{head}{w.kind},{w.severity},{ids},{_num(w.ttc_s, '.3f')},{_num(w.pet_s, '.3f')},"
            f"{_num(w.lat, '.7f')},{_num(w.lon, '.7f')},{_num(w.valid_until, '.3f')}\n"
        )
    return "".join(out)


@dataclass
class _HourFile:
    path: Path
    hour: int
    kind: str
    fh: object | None = None
    pending: list[bytes] = field(default_factory=list)
    pending_bytes: int = 0
    first_pending: float = 0.0
    last_write: float = 0.0
    rows_appended: int = 0


@dataclass
class WriterStats:
    rows_written: dict[str, int] = field(default_factory=lambda: {"objects": 0, "warnings": 0})
    bytes_written: int = 0
    files_closed: int = 0
    late_reopened: int = 0
    torn_rows_truncated: int = 0
    images_written: int = 0
    calibrations_written: int = 0
    retention_deleted: int = 0
    write_errors: int = 0


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: Path, data: bytes, fsync: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        if fsync:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)
    if fsync:
        _fsync_dir(path.parent)


def file_digest(path: Path) -> tuple[int, str, int]:
    """``(rows, sha256 hex, bytes)`` of an hour file (rows exclude the header line).

    A ``.gz`` file is hashed as stored; its rows are counted in the decompressed text.
    """
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
            size += len(block)
    opener = gzip.open if path.suffix == ".gz" else open
    lines = 0
    with opener(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            lines += block.count(b"\n")
    return max(0, lines - 1), h.hexdigest(), size


def truncate_torn_tail(path: Path) -> int:
    """Cut a partial last line (no trailing newline) off ``path``; returns bytes removed."""
    size = path.stat().st_size
    if size == 0:
        return 0
    with open(path, "r+b") as fh:
        fh.seek(size - 1)
        if fh.read(1) == b"\n":
            return 0
        # Walk back to the last newline, a block at a time.
        pos = size
        keep = 0
        while pos > 0:
            start = max(0, pos - 65536)
            fh.seek(start)
            block = fh.read(pos - start)
            i = block.rfind(b"\n")
            if i >= 0:
                keep = start + i + 1
                break
            pos = start
        fh.truncate(keep)
        fh.flush()
        os.fsync(fh.fileno())
    return size - keep


class ArchiveWriter:
    """The single writer of the archive; thread-safe (one internal lock).

    ``clock`` returns UTC epoch seconds and decides when hours close (inject a fake one in
    tests). Call :meth:`tick` periodically (the server does, every ~0.25 s); :meth:`close`
    at shutdown.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        clock: Callable[[], float] = time.time,
        flush_interval_s: float = 0.5,
        close_grace_s: float = 120.0,
        idle_close_s: float = 10.0,
        max_pending_bytes: int = 4 * 1024 * 1024,
        gzip_closed: bool = False,
        retention_days: float | None = None,
        max_disk_bytes: int | None = None,
        fsync: bool = True,
    ) -> None:
        self.root = Path(root)
        self.clock = clock
        self.flush_interval_s = flush_interval_s
        self.close_grace_s = close_grace_s
        self.idle_close_s = idle_close_s
        self.max_pending_bytes = max_pending_bytes
        self.gzip_closed = gzip_closed
        self.retention_days = retention_days
        self.max_disk_bytes = max_disk_bytes
        self.fsync = fsync
        self.stats = WriterStats()
        self._files: dict[tuple[str, int, str], _HourFile] = {}
        self._lock = threading.RLock()
        self._last_retention = 0.0
        #: Why the archive cannot be written right now (None: healthy). While set, new rows
        #: are refused (ArchiveError) so senders keep them and retry; rows already accepted
        #: stay buffered and :meth:`tick` retries them.
        self.failing: str | None = None
        self.failing_since: float | None = None
        self._last_probe = 0.0
        self.root.mkdir(parents=True, exist_ok=True)
        self.recover()

    # ---- start-up -------------------------------------------------------------------

    def recover(self) -> list[Path]:
        """Truncate torn last rows left by a crash; remove stale temporary files.

        Returns the files that were truncated.
        """
        fixed = []
        for path in sorted(self.root.glob("*/*/*.csv")) + sorted(self.root.glob("*/*.jsonl")):
            try:
                removed = truncate_torn_tail(path)
            except OSError as exc:
                log.error("cannot check %s for a torn row: %s", path, exc)
                continue
            if removed:
                log.warning("truncated a torn last row (%d bytes) of %s", removed, path)
                self.stats.torn_rows_truncated += 1
                fixed.append(path)
        for tmp in self.root.glob("*/*/*.tmp"):
            tmp.unlink(missing_ok=True)
        for tmp in self.root.glob("*/*/images/*.tmp"):
            tmp.unlink(missing_ok=True)
        return fixed

    # ---- writing --------------------------------------------------------------------

    def write_objects(self, msg: ObjectsMessage) -> int:
        """Buffer the rows of an objects message; returns the number of rows."""
        if not msg.objects:
            return 0
        self._append(msg.rsu_id, msg.ts, "objects", object_rows(msg), len(msg.objects))
        return len(msg.objects)

    def write_warnings(self, msg: WarningsMessage) -> int:
        if not msg.warnings:
            return 0
        self._append(msg.rsu_id, msg.ts, "warnings", warning_rows(msg), len(msg.warnings))
        return len(msg.warnings)

    def write_calibration(self, msg: CalibrationMessage) -> Path:
        """Append a calibration message to ``<rsu_id>/calibration.jsonl`` (fsynced)."""
        path = self.root / msg.rsu_id / CALIBRATION_FILE
        line = msg.model_dump_json(by_alias=True).encode() + b"\n"
        with self._lock:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                with open(path, "ab") as fh:
                    fh.write(line)
                    fh.flush()
                    if self.fsync:
                        os.fsync(fh.fileno())
            except OSError as exc:
                self._fail(f"cannot append to {path}: {exc}")
                raise ArchiveError(f"cannot append to {path}: {exc}") from exc
            self.stats.calibrations_written += 1
        return path

    def write_image(self, rsu_id: str, ts: float, jpeg: bytes) -> Path:
        """Store a JPEG as ``<rsu_id>/<date>/images/<ts>.jpg`` (atomic; same ts overwrites)."""
        date, _ = hour_parts(hour_of(ts))
        path = self.root / rsu_id / date / "images" / f"{ts:.3f}.jpg"
        with self._lock:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                _atomic_write(path, jpeg, self.fsync)
            except OSError as exc:
                self._fail(f"cannot write image {path}: {exc}")
                raise ArchiveError(f"cannot write image {path}: {exc}") from exc
            self.stats.images_written += 1
        return path

    def _path(self, rsu_id: str, hour: int, kind: str) -> Path:
        date, hh = hour_parts(hour)
        return self.root / rsu_id / date / f"{hh}{KINDS[kind][0]}"

    def _fail(self, why: str) -> None:
        self.stats.write_errors += 1
        if self.failing is None:
            self.failing_since = self.clock()
            log.error("archive not writable: %s", why)
        self.failing = why

    def check_writable(self) -> None:
        """Raise :class:`ArchiveError` while the archive is failing (see ``failing``)."""
        if self.failing is not None:
            raise ArchiveError(f"archive not writable: {self.failing}")

    def _probe(self) -> None:
        """While failing with nothing buffered to retry: try a small write in the root."""
        probe = self.root / ".write-probe.tmp"
        try:
            with open(probe, "wb") as fh:
                fh.write(b"\0" * 4096)
                fh.flush()
            probe.unlink()
        except OSError as exc:
            self.failing = f"cannot write in {self.root}: {exc}"
            probe.unlink(missing_ok=True)
            return
        log.info("archive writable again")
        self.failing = self.failing_since = None

    def _append(self, rsu_id: str, ts: float, kind: str, text: str, rows: int) -> None:
        hour = hour_of(ts)
        key = (rsu_id, hour, kind)
        data = text.encode()
        with self._lock:
            self.check_writable()
            hf = self._files.get(key)
            now = self.clock()
            if hf is None:
                hf = self._open(rsu_id, hour, kind, now)
            if not hf.pending:
                hf.first_pending = now
            hf.pending.append(data)
            hf.pending_bytes += len(data)
            hf.rows_appended += rows
            hf.last_write = now
            self.stats.rows_written[kind] += rows
            if hf.pending_bytes >= self.max_pending_bytes:
                self._flush_file(hf)

    def _open(self, rsu_id: str, hour: int, kind: str, now: float) -> _HourFile:
        path = self._path(rsu_id, hour, kind)
        gz = path.with_name(path.name + ".gz")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            reopened = self._forget_manifest(path)
            if gz.exists() and not path.exists():
                # Late data for a gzipped hour: put the text back and keep appending.
                with gzip.open(gz, "rb") as src, open(path, "wb") as dst:
                    shutil.copyfileobj(src, dst)
                gz.unlink()
                reopened = True
            if reopened:
                self.stats.late_reopened += 1
                log.info("late data reopens closed hour file %s", path)
            fh = open(path, "ab")  # stays open until the hour closes
            if fh.tell() == 0:
                fh.write((",".join(KINDS[kind][1]) + "\n").encode())
                fh.flush()  # the header is on disk before any row
        except OSError as exc:
            self._fail(f"cannot open hour file {path}: {exc}")
            raise ArchiveError(f"cannot open hour file {path}: {exc}") from exc
        hf = _HourFile(path=path, hour=hour, kind=kind, fh=fh, last_write=now)
        self._files[(rsu_id, hour, kind)] = hf
        return hf

    def _flush_file(self, hf: _HourFile) -> None:
        if not hf.pending:
            return
        data = b"".join(hf.pending)
        pos: int | None = None
        try:
            if hf.fh is None:  # closed after an earlier failed write
                hf.fh = open(hf.path, "ab")
            pos = hf.fh.tell()  # type: ignore[attr-defined]
            hf.fh.write(data)  # type: ignore[attr-defined]
            hf.fh.flush()  # type: ignore[attr-defined]
        except OSError as exc:
            # Disk full / read-only: part of the block may be on disk. Cut the file back to
            # the last whole row and keep the block buffered, so the file never holds a
            # torn row in its middle and no accepted row is lost; tick() retries.
            self._fail(f"cannot write {hf.path}: {exc}")
            self._rollback(hf, pos)
            raise ArchiveError(f"cannot write {hf.path}: {exc}") from exc
        hf.pending.clear()
        hf.pending_bytes = 0
        self.stats.bytes_written += len(data)
        if self.failing is not None:
            log.info("archive writable again (%s)", hf.path)
            self.failing = self.failing_since = None

    @staticmethod
    def _rollback(hf: _HourFile, pos: int | None) -> None:
        fh, hf.fh = hf.fh, None
        if fh is not None:
            try:
                fh.close()  # type: ignore[attr-defined]  # its buffer fails again: dropped
            except OSError:
                pass
        if pos is not None:
            try:
                os.truncate(hf.path, pos)
            except OSError as exc:
                log.error("cannot cut %s back to %d bytes: %s", hf.path, pos, exc)

    def flush(
        self, rsu_id: str | None = None, hours: range | None = None, *, quiet: bool = False
    ) -> None:
        """Write buffered rows now (all, or those of one RSU / some hours) — for queries.

        ``quiet``: a failed write is left to :meth:`tick` instead of raising (a query
        before a read still answers from what is on disk while the disk is full)."""
        with self._lock:
            if quiet and self.failing is not None:
                return
            for (rid, hour, _), hf in list(self._files.items()):
                if rsu_id is not None and rid != rsu_id:
                    continue
                if hours is not None and hour not in hours:
                    continue
                try:
                    self._flush_file(hf)
                except ArchiveError:
                    if not quiet:
                        raise

    # ---- closing --------------------------------------------------------------------

    def tick(self) -> None:
        """Flush due buffers, close finished hours, apply retention (at most once a minute).

        Raises ArchiveError when a buffer cannot be written (it stays buffered)."""
        with self._lock:
            now = self.clock()
            if self.failing is not None and not any(h.pending for h in self._files.values()):
                if now - self._last_probe >= 1.0:
                    self._last_probe = now
                    self._probe()
            for key, hf in list(self._files.items()):
                if hf.pending and (
                    now - hf.first_pending >= self.flush_interval_s or self.failing is not None
                ):
                    self._flush_file(hf)
                hour_end = (hf.hour + 1) * 3600
                if now >= hour_end + self.close_grace_s and now - hf.last_write >= min(
                    self.idle_close_s, self.close_grace_s
                ):
                    self._close(key, hf)
            if (self.retention_days or self.max_disk_bytes) and now - self._last_retention > 60:
                self._last_retention = now
                self.apply_retention()

    def _close(self, key: tuple[str, int, str], hf: _HourFile) -> None:
        self._flush_file(hf)
        fh = hf.fh
        if fh is None:
            fh = hf.fh = open(hf.path, "ab")
        try:
            if self.fsync:
                os.fsync(fh.fileno())  # type: ignore[union-attr]
            fh.close()  # type: ignore[union-attr]
        except OSError as exc:
            self.stats.write_errors += 1
            log.error("cannot close %s: %s", hf.path, exc)
        del self._files[key]
        path = hf.path
        if self.gzip_closed:
            gz = path.with_name(path.name + ".gz")
            tmp = gz.with_name(gz.name + ".tmp")
            with open(path, "rb") as src, gzip.open(tmp, "wb") as dst:
                shutil.copyfileobj(src, dst)
            if self.fsync:
                with open(tmp, "rb") as fh2:
                    os.fsync(fh2.fileno())
            os.replace(tmp, gz)
            path.unlink()
            path = gz
        rows, sha, size = file_digest(path)
        self._update_manifest(
            path.parent,
            path.name,
            {"rows": rows, "sha256": sha, "bytes": size, "closed_at": round(self.clock(), 3)},
        )
        self.stats.files_closed += 1
        log.debug("closed %s (%d rows)", path, rows)

    def close(self) -> None:
        """Shutdown: flush and fsync every open file; hours already over are closed."""
        with self._lock:
            now = self.clock()
            for key, hf in list(self._files.items()):
                try:
                    if now >= (hf.hour + 1) * 3600:
                        self._close(key, hf)
                        continue
                    self._flush_file(hf)
                    if hf.fh is not None:
                        if self.fsync:
                            os.fsync(hf.fh.fileno())  # type: ignore[attr-defined]
                        hf.fh.close()  # type: ignore[attr-defined]
                except OSError as exc:
                    log.error(
                        "cannot close %s: %s (%d rows buffered are lost)",
                        hf.path,
                        exc,
                        len(hf.pending),
                    )
                self._files.pop(key, None)

    @property
    def open_files(self) -> list[Path]:
        with self._lock:
            return [hf.path for hf in self._files.values()]

    # ---- manifest -------------------------------------------------------------------

    def _read_manifest(self, day_dir: Path) -> dict[str, dict]:
        path = day_dir / MANIFEST
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            log.error("unreadable manifest %s (%s); starting a new one", path, exc)
            return {}
        return doc.get("files", {}) if isinstance(doc, dict) else {}

    def _write_manifest(self, day_dir: Path, files: dict[str, dict]) -> None:
        doc = {"files": dict(sorted(files.items()))}
        _atomic_write(day_dir / MANIFEST, json.dumps(doc, indent=1).encode() + b"\n", self.fsync)

    def _update_manifest(self, day_dir: Path, name: str, entry: dict) -> None:
        files = self._read_manifest(day_dir)
        files.pop(name + ".gz" if not name.endswith(".gz") else name[:-3], None)
        files[name] = entry
        self._write_manifest(day_dir, files)

    def _forget_manifest(self, path: Path) -> bool:
        """Remove the entries of ``path`` (and its .gz) before appending; True if any."""
        files = self._read_manifest(path.parent)
        hit = [n for n in (path.name, path.name + ".gz") if n in files]
        if hit:
            for n in hit:
                del files[n]
            self._write_manifest(path.parent, files)
        return bool(hit)

    def manifest(self, rsu_id: str, date: str) -> dict[str, dict]:
        """Entries of the manifest of one day: ``{file name: {rows, sha256, bytes, ...}}``."""
        return self._read_manifest(self.root / rsu_id / date)

    # ---- retention ------------------------------------------------------------------

    def apply_retention(self) -> list[Path]:
        """Delete dates older than ``retention_days`` and, beyond ``max_disk_bytes``, the
        oldest dates; never a date with a file open. Returns the deleted date folders."""
        with self._lock:
            open_dirs = {hf.path.parent for hf in self._files.values()}
            days = sorted(
                (d.name, d) for d in self.root.glob("*/*") if d.is_dir() and DATE_RE.match(d.name)
            )
            deleted: list[Path] = []
            if self.retention_days:
                cutoff = hour_parts(hour_of(self.clock() - self.retention_days * 86400))[0]
                for name, d in days:
                    if name < cutoff and d not in open_dirs:
                        shutil.rmtree(d, ignore_errors=True)
                        deleted.append(d)
            if self.max_disk_bytes:
                remaining = [(n, d) for n, d in days if d not in deleted]
                sizes = {d: _tree_size(d) for _, d in remaining}
                total = sum(sizes.values())
                for _, d in remaining:
                    if total <= self.max_disk_bytes:
                        break
                    if d in open_dirs:
                        continue
                    shutil.rmtree(d, ignore_errors=True)
                    total -= sizes[d]
                    deleted.append(d)
            for d in deleted:
                log.info("retention deleted %s", d)
            self.stats.retention_deleted += len(deleted)
            return deleted


def _tree_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


# ---- reading helpers (REST API) ---------------------------------------------------------


def list_rsus(root: Path) -> list[str]:
    from rsu.messages import RSU_ID_PATTERN

    pat = re.compile(RSU_ID_PATTERN)
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if p.is_dir() and pat.match(p.name))


def iter_files(root: Path, rsu_id: str) -> Iterator[tuple[str, Path]]:
    """``(relative path, path)`` of every archive file of one RSU (images included)."""
    base = root / rsu_id
    if not base.is_dir():
        return
    for p in sorted(base.rglob("*")):
        if p.is_file() and not p.name.endswith(".tmp"):
            yield p.relative_to(root).as_posix(), p


def archived_keys(root: Path, since_ts: float) -> dict[tuple[str, str], set[tuple[int, int]]]:
    """``(seq, ts in ms)`` of every message with rows in the hour files modified since
    ``since_ts``, per ``(rsu_id, type)`` — so that after a restart a store-and-forward
    resend of a message the previous process already archived is recognised.

    Reads only the first three cells of each row (ts, rsu_id, seq); gzipped (closed, old)
    hours are skipped.
    """
    out: dict[tuple[str, str], set[tuple[int, int]]] = {}
    for path in root.glob("*/*/*.csv"):
        try:
            if path.stat().st_mtime < since_ts:
                continue
            kind = "warnings" if path.name.endswith(".warnings.csv") else "objects"
            with open(path, "rb") as fh:
                next(fh, None)  # header
                for line in fh:
                    parts = line.split(b",", 3)
                    if len(parts) < 4 or not line.endswith(b"\n"):
                        continue
                    try:
                        key = (int(parts[2]), round(float(parts[0]) * 1000))
                    except ValueError:
                        continue
                    out.setdefault((parts[1].decode(errors="replace"), kind), set()).add(key)
        except OSError as exc:
            log.error("cannot read %s for restart de-duplication: %s", path, exc)
    return out


def read_calibrations(root: Path, rsu_id: str) -> list[dict]:
    """Every calibration message stored for ``rsu_id`` (oldest first)."""
    path = root / rsu_id / CALIBRATION_FILE
    out = []
    try:
        with open(path, encoding="utf-8") as fh:
            for line in fh:
                line = line.strip()
                if not line:
                    continue
                try:
                    out.append(json.loads(line))
                except ValueError:
                    log.warning("skipping an unreadable line of %s", path)
    except FileNotFoundError:
        pass
    return out
