"""Offline validation of an RSU's archived results by re-running detection on its snapshots.

Seed 001: "the validation algorithm on the server will analyze the image data sent from
the edge device ... The detection results will be used to validate the analysis results
from the edge device." ``rsu-server validate`` does that for one RSU and one UTC hour:

1. every archived snapshot ``<archive>/<rsu_id>/<date>/images/<ts>.jpg`` of the hour is
   decoded and run through a detector (``fastestdet[:PATH]`` or ``yolo:PATH``; the
   weight-free ``motion`` detector needs a video, not single frames);
2. the archived object rows of the frame nearest the snapshot's ``ts`` (within
   ``ts_s``, default 0.05 s) are taken from ``<HH>.csv`` (or ``<HH>.csv.gz``);
3. the camera in effect at the snapshot — the newest ``calibration.jsonl`` entry whose
   ``ts`` is not after it (the oldest one when all are later) — projects each row's ground
   position ``(x_m, y_m, 0)`` into the image, and rows and detected boxes are paired by a
   minimum-cost assignment (Hungarian, :func:`scipy.optimize.linear_sum_assignment`) on
   the pixel distance between the projected point and the box's bottom-centre. A pair is
   allowed only when the projected point lies inside the box grown by ``box_margin`` of
   its width/height on each side: an edge position is the centre of the vehicle's
   footprint, which projects inside the vehicle's box but not onto its bottom edge, so a
   box-relative gate works at any resolution where a fixed pixel radius would not;
4. the detected boxes are also placed on the ground (bottom-centre ray ∩ ground, the
   coarse box fallback of :func:`rsu.localize.box_ground_points`) and compared in metres
   with the paired rows. That estimate is the near edge of the vehicle, not its footprint
   centre, so on real data expect a bias of up to about half a vehicle length along the
   viewing direction; ``position_m`` (default 2.5 m) is the stated tolerance.

The report gives count agreement (archived rows vs detections per snapshot), the matched
fractions of both sides, median / 90th-percentile pixel and metre differences, the
fraction of positioned rows that match within ``position_m``, and class agreement.

This is an offline tool that needs the edge runtime (cv2, onnxruntime, the detector
models) — the same distribution here. The back office's serving process never imports
this module; the vision imports below are made inside :func:`validate` only.
"""

from __future__ import annotations

import csv
import gzip
import io
import logging
import math
import re
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rsu.errors import InputError
from rsu.messages import RSU_ID_PATTERN
from server.archive import hour_index, hour_of, hour_parts, list_rsus, read_calibrations
from server.query import hour_file

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

HOUR_RE = re.compile(r"^(\d{4}-\d{2}-\d{2})[T ](\d{2})$")
#: Classes a ``vehicle`` row (motion detector) agrees with.
VEHICLE_CLASSES = frozenset({"car", "suv", "van", "pickup", "bus", "truck", "vehicle"})
#: Assignment cost of a forbidden pair (outside the gate); far above any pixel distance.
_FORBIDDEN = 1e12


class ValidationError(InputError):
    """The archive, RSU, hour or calibration to validate against is missing or unusable."""


@dataclass(frozen=True)
class Tolerances:
    """Pairing and agreement tolerances.

    Attributes:
        ts_s: largest |snapshot ts − frame ts|, s, for rows to belong to a snapshot.
        box_margin: a row may pair with a box when its projected ground point lies inside
            the box grown by this fraction of the box's width / height on each side.
        position_m: a paired row agrees in position when the detection's ground point is
            within this many metres of the row's (x_m, y_m).
    """

    ts_s: float = 0.05
    box_margin: float = 0.25
    position_m: float = 2.5

    def __post_init__(self) -> None:
        for name in ("ts_s", "box_margin", "position_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValidationError(f"tolerance {name} must be a finite number >= 0, got {value}")


@dataclass(frozen=True)
class ArchivedRows:
    """Object rows of an hour file (parallel arrays, one entry per row).

    Attributes:
        ts: (N,) frame timestamps, UTC epoch s.
        xy: (N, 2) ground positions x_m, y_m, m (NaN where the row has none).
        cls: (N,) class names.
        ids: (N,) object (track) ids.
    """

    ts: FloatArray
    xy: FloatArray
    cls: NDArray[np.str_]
    ids: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.ts)


# ---- archive access ---------------------------------------------------------------------


def parse_hour(text: str) -> int:
    """Hour index (hours since the epoch) of ``YYYY-MM-DDTHH`` (or ``YYYY-MM-DD HH``), UTC."""
    m = HOUR_RE.match(text.strip()) if isinstance(text, str) else None
    if m is None:
        raise ValidationError(f"hour must look like YYYY-MM-DDTHH (UTC), got {text!r}")
    date, hh = m.groups()
    try:
        hour = hour_index(date, hh)
    except (ValueError, OverflowError):
        raise ValidationError(f"hour {text!r} is not a valid UTC date and hour") from None
    if hour_parts(hour) != (date, hh):  # e.g. 2026-02-30 or hour 24 normalised away
        raise ValidationError(f"hour {text!r} is not a valid UTC date and hour")
    return hour


def hour_label(hour: int) -> str:
    """``YYYY-MM-DDTHH`` of an hour index."""
    date, hh = hour_parts(hour)
    return f"{date}T{hh}"


def find_snapshots(root: Path, rsu_id: str, hour: int) -> list[tuple[float, Path]]:
    """``(ts, path)`` of every snapshot of ``rsu_id`` whose ts falls in ``hour``, by ts."""
    date, _ = hour_parts(hour)
    out = []
    images = root / rsu_id / date / "images"
    if not images.is_dir():
        return out
    for p in images.glob("*.jpg"):
        try:
            ts = float(p.stem)
        except ValueError:
            log.warning("skipping %s: its name is not a timestamp", p)
            continue
        if math.isfinite(ts) and hour_of(ts) == hour:
            out.append((ts, p))
    return sorted(out)


def _float_cell(cell: str) -> float:
    try:
        return float(cell) if cell else math.nan
    except ValueError:
        return math.nan


def read_object_rows(path: Path) -> ArchivedRows:
    """The object rows of one hour file (``.csv`` or ``.csv.gz``), header checked.

    Rows with an unreadable ts are skipped (logged); empty positions become NaN.
    """
    try:
        raw = gzip.open(path, "rb").read() if path.suffix == ".gz" else path.read_bytes()
    except (OSError, EOFError) as exc:
        raise ValidationError(f"cannot read {path}: {exc}") from exc
    reader = csv.DictReader(io.StringIO(raw.decode("utf-8", errors="replace")))
    need = {"ts", "id", "class", "x_m", "y_m"}
    if reader.fieldnames is None or not need <= set(reader.fieldnames):
        raise ValidationError(
            f"{path}: header lacks the columns {sorted(need - set(reader.fieldnames or []))}"
        )
    ts, xy, cls, ids = [], [], [], []
    bad = 0
    for row in reader:
        t = _float_cell(row.get("ts") or "")
        if not math.isfinite(t):
            bad += 1
            continue
        ts.append(t)
        xy.append((_float_cell(row.get("x_m") or ""), _float_cell(row.get("y_m") or "")))
        cls.append(row.get("class") or "")
        try:
            ids.append(int(row.get("id") or -1))
        except ValueError:
            ids.append(-1)
    if bad:
        log.warning("%s: skipped %d rows with an unreadable ts", path, bad)
    return ArchivedRows(
        ts=np.asarray(ts, dtype=np.float64),
        xy=np.asarray(xy, dtype=np.float64).reshape(-1, 2),
        cls=np.asarray(cls, dtype=str),
        ids=np.asarray(ids, dtype=np.int64),
    )


def _concat(parts: Sequence[ArchivedRows]) -> ArchivedRows:
    return ArchivedRows(
        ts=np.concatenate([p.ts for p in parts]),
        xy=np.concatenate([p.xy for p in parts]).reshape(-1, 2),
        cls=np.concatenate([p.cls for p in parts]).astype(str),
        ids=np.concatenate([p.ids for p in parts]),
    )


def rows_at(
    rows: ArchivedRows, ts: float, tol_s: float, frames: FloatArray | None = None
) -> tuple[float | None, NDArray[np.intp]]:
    """``(frame ts, row indices)`` of the frame nearest ``ts`` within ``tol_s``.

    ``(None, [])`` when no frame is that close (the edge archived no object at the
    snapshot's frame: an archived count of zero). ``frames``: ``np.unique(rows.ts)``,
    when the caller already has it.
    """
    if len(rows) == 0:
        return None, np.zeros(0, dtype=np.intp)
    if frames is None:
        frames = np.unique(rows.ts)
    k = int(np.argmin(np.abs(frames - ts)))
    if abs(frames[k] - ts) > tol_s:
        return None, np.zeros(0, dtype=np.intp)
    return float(frames[k]), np.flatnonzero(rows.ts == frames[k])


def select_calibration(calibrations: Sequence[dict[str, Any]], ts: float) -> dict[str, Any]:
    """The calibration in effect at ``ts``: the newest not after it, else the oldest."""
    timed = [c for c in calibrations if isinstance(c.get("ts"), (int, float))]
    if not timed:
        raise ValidationError("no calibration entry carries a ts")
    timed.sort(key=lambda c: float(c["ts"]))
    before = [c for c in timed if float(c["ts"]) <= ts]
    return before[-1] if before else timed[0]


def camera_from_calibration(doc: dict[str, Any], image_size: tuple[int, int]) -> Any:
    """A :class:`calibration.camera.Camera` from a calibration message.

    ``R``, ``T`` (scene frame) are used when present, otherwise the pose fields
    ``camera_height_m``, ``tilt_deg``, ``roll_deg``. ``cx``, ``cy`` default to the image
    centre and ``k1`` to 0. When the message names the ``image_size`` it was calibrated
    at and the snapshot differs, f, cx, cy are scaled (snapshots may be downscaled).
    """
    from calibration.camera import Camera
    from calibration.errors import CalibrationError

    w, h = image_size
    try:
        f = float(doc["f_px"])
        cal_size = doc.get("image_size")
        cw, ch = (float(cal_size[0]), float(cal_size[1])) if cal_size else (w, h)
        cx = float(doc.get("cx", cw / 2.0))
        cy = float(doc.get("cy", ch / 2.0))
        if (cw, ch) != (w, h):
            f, cx, cy = f * w / cw, cx * w / cw, cy * h / ch
        k1 = float(doc.get("k1", 0.0))
        sx = float(doc.get("sx", 1.0))
        if doc.get("R") is not None and doc.get("T") is not None:
            return Camera(
                f=f,
                cx=cx,
                cy=cy,
                R=np.asarray(doc["R"], dtype=np.float64),
                T=np.asarray(doc["T"], dtype=np.float64),
                k1=k1,
                sx=sx,
                image_size=(w, h),
            )
        return Camera.from_pose(
            f,
            float(doc["camera_height_m"]),
            math.radians(float(doc["tilt_deg"])),
            math.radians(float(doc.get("roll_deg") or 0.0)),
            cx=cx,
            cy=cy,
            k1=k1,
            sx=sx,
            image_size=(w, h),
        )
    except (KeyError, TypeError, ValueError, CalibrationError) as exc:
        raise ValidationError(
            f"calibration version {doc.get('calib_version')} cannot make a camera: {exc!r}"
        ) from None


# ---- comparison -------------------------------------------------------------------------


def match_rows_to_boxes(
    uv: FloatArray, boxes: FloatArray, box_margin: float
) -> tuple[NDArray[np.intp], NDArray[np.intp], FloatArray]:
    """Pair projected rows with boxes (minimum total pixel distance, gated by the boxes).

    Args:
        uv: (R, 2) projected ground points of the rows, px (NaN rows never pair).
        boxes: (D, 4) detected boxes x1, y1, x2, y2, px.
        box_margin: gate growth, fraction of the box width / height on each side.

    Returns:
        ``(row indices, box indices, pixel distances)`` of the pairs, each (M,).
    """
    from scipy.optimize import linear_sum_assignment

    empty = (np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0))
    if len(uv) == 0 or len(boxes) == 0:
        return empty
    b = np.asarray(boxes, dtype=np.float64)
    bottom = np.column_stack([(b[:, 0] + b[:, 2]) / 2.0, b[:, 3]])
    dist = np.linalg.norm(uv[:, None, :] - bottom[None, :, :], axis=2)  # (R, D)
    mx = box_margin * (b[:, 2] - b[:, 0])
    my = box_margin * (b[:, 3] - b[:, 1])
    u, v = uv[:, 0:1], uv[:, 1:2]
    inside = (
        (u >= b[:, 0] - mx) & (u <= b[:, 2] + mx) & (v >= b[:, 1] - my) & (v <= b[:, 3] + my)
    )  # NaN compares False: unprojectable rows never pair
    cost = np.where(inside, dist, _FORBIDDEN)
    r, d = linear_sum_assignment(cost)
    keep = inside[r, d]
    return r[keep].astype(np.intp), d[keep].astype(np.intp), dist[r[keep], d[keep]]


def _classes_agree(a: str, b: str) -> bool:
    if a == b:
        return True
    # A "vehicle" (motion detector) agrees with any vehicle kind.
    return "vehicle" in (a, b) and a in VEHICLE_CLASSES and b in VEHICLE_CLASSES


def _stat(values: Sequence[float], q: float) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.percentile(finite, q)) if finite else None


def _frac(num: int, den: int) -> float | None:
    return num / den if den else None


def _load_rows(
    root: Path, rsu_id: str, hour: int, snapshots: Sequence[float], tol: float
) -> tuple[ArchivedRows, list[str]]:
    """Rows of ``hour`` plus those of a neighbouring hour a boundary snapshot may need."""
    path = hour_file(root, rsu_id, hour, "objects")
    if path is None:
        date, hh = hour_parts(hour)
        raise ValidationError(
            f"no object archive for RSU {rsu_id!r} hour {hour_label(hour)}: "
            f"{root / rsu_id / date / f'{hh}.csv'}[.gz] does not exist"
        )
    parts, used = [read_object_rows(path)], [str(path)]
    for other in (hour - 1, hour + 1):
        if any(hour_of(t - tol) == other or hour_of(t + tol) == other for t in snapshots):
            p = hour_file(root, rsu_id, other, "objects")
            if p is not None:
                parts.append(read_object_rows(p))
                used.append(str(p))
    return _concat(parts), used


def validate(
    root: str | Path,
    rsu_id: str,
    hour: int | str,
    *,
    detector: str | Any = "fastestdet",
    tolerances: Tolerances | None = None,
    max_snapshots: int | None = None,
) -> dict[str, Any]:
    """Re-run detection on one hour of an RSU's snapshots and compare with its rows.

    Args:
        root: archive root.
        rsu_id: the RSU.
        hour: hour index (hours since the epoch) or ``YYYY-MM-DDTHH`` (UTC).
        detector: a ``KIND[:MODEL]`` spec for :func:`rsu.detect.create_detector`, or an
            object with ``detect(frame) -> Detections``.
        tolerances: see :class:`Tolerances`.
        max_snapshots: validate at most this many snapshots, evenly spread over the hour.

    Returns:
        A JSON-able report: totals and agreement figures at the top level (pixel
        differences in px, metre differences in m; None where nothing was comparable),
        ``snapshots_detail`` with one entry per snapshot. ``count_diff`` is detections −
        rows. ``rows_matched_frac`` is over rows with a position, ``detections_matched_frac``
        over detections with a ground point; rows without a position (an edge track not
        yet placed) cannot pair, so they lower the latter. ``position_agree_frac``: rows
        paired with a detection whose ground point is within ``position_m``, over rows
        with a position.

    Raises:
        ValidationError: missing archive, RSU, hour file, snapshots or calibration.
    """
    tol = tolerances or Tolerances()
    root = Path(root)
    hour_i = parse_hour(hour) if isinstance(hour, str) else int(hour)
    label = hour_label(hour_i)
    if not root.is_dir():
        raise ValidationError(f"archive directory {root} does not exist")
    if not isinstance(rsu_id, str) or not re.fullmatch(RSU_ID_PATTERN, rsu_id):
        raise ValidationError(f"RSU id must match {RSU_ID_PATTERN}, got {rsu_id!r}")
    if not (root / rsu_id).is_dir():
        known = ", ".join(list_rsus(root)) or "none"
        raise ValidationError(f"RSU {rsu_id!r} is not in archive {root} (RSUs: {known})")
    snaps = find_snapshots(root, rsu_id, hour_i)
    if not snaps:
        date, _ = hour_parts(hour_i)
        raise ValidationError(
            f"no snapshots of RSU {rsu_id!r} in hour {label} "
            f"(looked in {root / rsu_id / date / 'images'})"
        )
    if max_snapshots is not None:
        if max_snapshots < 1:
            raise ValidationError(f"max_snapshots must be >= 1, got {max_snapshots}")
        if len(snaps) > max_snapshots:
            pick = np.unique(np.linspace(0, len(snaps) - 1, max_snapshots).round().astype(int))
            snaps = [snaps[i] for i in pick]
    rows, row_files = _load_rows(root, rsu_id, hour_i, [t for t, _ in snaps], tol.ts_s)
    calibrations = read_calibrations(root, rsu_id)
    if not calibrations:
        raise ValidationError(
            f"RSU {rsu_id!r} has no calibration ({root / rsu_id / 'calibration.jsonl'}): "
            "positions cannot be compared without a camera"
        )

    # The vision runtime, only now (see the module docstring).
    import cv2

    from rsu.localize import box_ground_points

    if isinstance(detector, str):
        from rsu.detect import create_detector, parse_detector_spec

        if parse_detector_spec(detector)[0] == "motion":
            raise ValidationError(
                "the motion detector needs a video, not single snapshots: "
                "use fastestdet[:PATH] or yolo:PATH"
            )
        spec = detector
        det = create_detector(detector)
    else:
        spec, det = getattr(detector, "name", type(detector).__name__), detector

    details: list[dict[str, Any]] = []
    px_all: list[float] = []
    m_all: list[float] = []
    n_rows = n_pos = n_dets = n_dets_ground = n_matched = n_pos_agree = n_cls_agree = 0
    n_equal = unreadable = 0
    cams: dict[tuple[int, int, int], Any] = {}
    frames = np.unique(rows.ts)
    used_versions: set[Any] = set()
    for ts, path in snaps:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            log.warning("skipping unreadable snapshot %s", path)
            unreadable += 1
            continue
        h, w = image.shape[:2]
        cal = select_calibration(calibrations, ts)
        key = (id(cal), w, h)
        if key not in cams:
            cams[key] = camera_from_calibration(cal, (w, h))
        camera = cams[key]
        used_versions.add(cal.get("calib_version"))

        dets = det.detect(image)
        boxes = np.asarray(dets.xyxy, dtype=np.float64).reshape(-1, 4)
        det_cls = [str(c) for c in dets.class_name]
        det_ground = box_ground_points(camera, boxes) if len(boxes) else np.zeros((0, 2))

        frame_ts, idx = rows_at(rows, ts, tol.ts_s, frames)
        xy = rows.xy[idx]
        positioned = np.all(np.isfinite(xy), axis=1)
        uv = np.full((len(idx), 2), np.nan)
        if positioned.any():
            uv[positioned] = camera.project(
                np.column_stack([xy[positioned], np.zeros(int(positioned.sum()))])
            )
        ri, di, px = match_rows_to_boxes(uv, boxes, tol.box_margin)
        m = np.linalg.norm(det_ground[di] - xy[ri], axis=1) if len(ri) else np.zeros(0)
        row_cls = rows.cls[idx]
        cls_ok = sum(
            _classes_agree(str(row_cls[r]), det_cls[d]) for r, d in zip(ri, di, strict=True)
        )
        pos_ok = int(np.sum(np.isfinite(m) & (m <= tol.position_m)))

        n_rows += len(idx)
        n_pos += int(positioned.sum())
        n_dets += len(boxes)
        n_dets_ground += int(np.all(np.isfinite(det_ground), axis=1).sum())
        n_matched += len(ri)
        n_pos_agree += pos_ok
        n_cls_agree += cls_ok
        n_equal += int(len(idx) == len(boxes))
        px_all += px.tolist()
        m_all += m.tolist()
        details.append(
            {
                "ts": round(ts, 3),
                "frame_ts": None if frame_ts is None else round(frame_ts, 3),
                "calib_version": cal.get("calib_version"),
                "rows": len(idx),
                "rows_positioned": int(positioned.sum()),
                "detections": len(boxes),
                "count_diff": len(boxes) - len(idx),
                "matched": len(ri),
                "position_agree": pos_ok,
                "px_median": _stat(px.tolist(), 50),
                "m_median": _stat(m.tolist(), 50),
            }
        )
    if not details:
        raise ValidationError(f"none of the {len(snaps)} snapshots of hour {label} is readable")

    n_snap = len(details)
    count_diffs = [d["count_diff"] for d in details]
    return {
        "rsu_id": rsu_id,
        "hour": label,
        "detector": spec,
        "tolerances": asdict(tol),
        "calib_versions": sorted(used_versions, key=str),
        "row_files": row_files,
        "snapshots": n_snap,
        "snapshots_unreadable": unreadable,
        "snapshots_with_rows": sum(d["frame_ts"] is not None for d in details),
        "rows": n_rows,
        "rows_positioned": n_pos,
        "detections": n_dets,
        "detections_on_ground": n_dets_ground,
        "count_equal_frac": n_equal / n_snap,
        "count_diff_sum": int(sum(count_diffs)),
        "count_abs_diff_mean": float(np.mean(np.abs(count_diffs))),
        "matched": n_matched,
        "rows_matched_frac": _frac(n_matched, n_pos),
        "detections_matched_frac": _frac(n_matched, n_dets_ground),
        "position_agree_frac": _frac(n_pos_agree, n_pos),
        "class_agree_frac": _frac(n_cls_agree, n_matched),
        "px_diff_median": _stat(px_all, 50),
        "px_diff_p90": _stat(px_all, 90),
        "m_diff_median": _stat(m_all, 50),
        "m_diff_p90": _stat(m_all, 90),
        "snapshots_detail": details,
    }


SUMMARY_KEYS = (
    "snapshots",
    "snapshots_with_rows",
    "rows",
    "rows_positioned",
    "detections",
    "detections_on_ground",
    "count_equal_frac",
    "count_diff_sum",
    "count_abs_diff_mean",
    "matched",
    "rows_matched_frac",
    "detections_matched_frac",
    "position_agree_frac",
    "class_agree_frac",
    "px_diff_median",
    "px_diff_p90",
    "m_diff_median",
    "m_diff_p90",
)


def format_report(report: dict[str, Any]) -> str:
    """The report as text for a person: a per-snapshot table, then the summary."""
    from rsu.bench.report import format_table

    cols = (
        "snapshot_utc",
        "frame_dt_ms",
        "rows",
        "detections",
        "count_diff",
        "matched",
        "position_agree",
        "px_median",
        "m_median",
    )
    rows = []
    for d in report["snapshots_detail"]:
        row = {c: ("-" if d.get(c) is None else d[c]) for c in cols}
        ts = float(d["ts"])
        sec, ms = divmod(round(ts * 1000), 1000)
        row["snapshot_utc"] = time.strftime("%H:%M:%S", time.gmtime(sec)) + f".{ms:03d}"
        if d["frame_ts"] is not None:
            row["frame_dt_ms"] = f"{(d['frame_ts'] - ts) * 1e3:+.0f}"
        rows.append(row)
    tol = report["tolerances"]
    lines = [
        f"validation of RSU {report['rsu_id']} hour {report['hour']} "
        f"(detector {report['detector']}, calibration {report['calib_versions']}; "
        f"ts ±{tol['ts_s']} s, box margin {tol['box_margin']}, position ±{tol['position_m']} m)",
        format_table(rows, cols),
        "",
    ]
    for k in SUMMARY_KEYS:
        v = report[k]
        text = "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        lines.append(f"{k:>24}: {text}")
    return "\n".join(lines)


__all__ = [
    "ArchivedRows",
    "Tolerances",
    "ValidationError",
    "camera_from_calibration",
    "find_snapshots",
    "format_report",
    "match_rows_to_boxes",
    "parse_hour",
    "read_object_rows",
    "rows_at",
    "select_calibration",
    "validate",
]
