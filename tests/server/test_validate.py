"""``rsu-server validate``: re-detection on archived snapshots vs the archived rows.

The archives are built from real frames of ``clips/video03.avi``: each frame is stored as a
JPEG snapshot and FastestDet's boxes on the decoded JPEG become the archived rows, placed
on the ground with a made-up camera (f 300 px, 8 m high, tilted 15° down, 320×240) by the
same bottom-centre ray the validator uses — so the untouched archive must agree fully and
every perturbation (dropped rows, shifted positions, late frames) is a known difference.
"""

from __future__ import annotations

import gzip
import json
import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from calibration.camera import Camera
from rsu.messages import ObjectsMessage
from server.archive import CALIBRATION_FILE, OBJECT_COLUMNS, hour_parts, object_rows
from server.cli import main as cli_main
from server.validate import (
    Tolerances,
    ValidationError,
    match_rows_to_boxes,
    parse_hour,
    rows_at,
    select_calibration,
    validate,
)

RSU = "rsu-test"
HOUR = 491_000  # 2026-01-05T08 UTC
HOUR_LABEL = "T".join(hour_parts(HOUR))
FRAMES = (120, 240, 300, 360, 420)
SNAP_EVERY_S = 10.0
CAMERA = Camera.from_pose(300.0, 8.0, math.radians(15.0), cx=160.0, cy=120.0, image_size=(320, 240))


@pytest.fixture(scope="module")
def model_path(shared_data: Path) -> Path:
    path = shared_data / "models" / "FastestDet.onnx"
    if not path.is_file():
        pytest.skip(f"FastestDet model not found at {path}")
    return path


@pytest.fixture(scope="module")
def detector(model_path: Path):
    from rsu.detect import create_detector

    return create_detector(f"fastestdet:{model_path}")


@pytest.fixture(scope="module")
def snapshots(shared_data: Path, detector) -> list[dict]:
    """Per clip frame: ts, JPEG bytes and the rows derived from FastestDet on the JPEG."""
    import cv2

    from rsu.localize import box_ground_points

    cap = cv2.VideoCapture(str(shared_data / "clips" / "video03.avi"))
    out = []
    try:
        for k, index in enumerate(FRAMES):
            cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            ok, frame = cap.read()
            assert ok, f"video03.avi frame {index} unreadable"
            ok, jpg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 95])
            assert ok
            image = cv2.imdecode(jpg, cv2.IMREAD_COLOR)
            dets = detector.detect(image)
            ground = box_ground_points(CAMERA, np.asarray(dets.xyxy, dtype=np.float64))
            objects = []
            for i, (cls, conf) in enumerate(zip(dets.class_name, dets.confidence, strict=True)):
                rec = {"id": 100 * k + i, "class": str(cls), "conf": float(conf)}
                if np.all(np.isfinite(ground[i])) and np.all(np.abs(ground[i]) < 1e4):
                    rec.update(x_m=float(ground[i, 0]), y_m=float(ground[i, 1]))
                objects.append(rec)
            ts = HOUR * 3600 + 100.0 + SNAP_EVERY_S * k
            out.append({"ts": ts, "frame": index, "jpeg": jpg.tobytes(), "objects": objects})
    finally:
        cap.release()
    positioned = sum("x_m" in o for s in out for o in s["objects"])
    unpositioned = sum("x_m" not in o for s in out for o in s["objects"])
    # The fixture is only meaningful with vehicles on the ground and some above the horizon.
    assert positioned >= 8 and unpositioned >= 1, (positioned, unpositioned)
    return out


def build_archive(
    root: Path,
    snapshots: list[dict],
    edit: Callable[[int, list[dict]], list[dict]] | None = None,
    ts_offset: float = 0.0,
    gz: bool = False,
) -> Path:
    """An archive of one RSU and hour; ``edit(k, objects)`` perturbs snapshot k's rows."""
    date, hh = hour_parts(HOUR)
    day = root / RSU / date
    (day / "images").mkdir(parents=True)
    text = ",".join(OBJECT_COLUMNS) + "\n"
    for k, snap in enumerate(snapshots):
        (day / "images" / f"{snap['ts']:.3f}.jpg").write_bytes(snap["jpeg"])
        objects = [dict(o) for o in snap["objects"]]
        if edit is not None:
            objects = edit(k, objects)
        msg = ObjectsMessage.model_validate(
            {
                "type": "objects",
                "rsu_id": RSU,
                "seq": k,
                "ts": snap["ts"] + ts_offset,
                "frame": snap["frame"],
                "objects": objects,
            }
        )
        text += object_rows(msg)
    csv_path = day / f"{hh}.csv"
    if gz:
        csv_path.with_name(csv_path.name + ".gz").write_bytes(gzip.compress(text.encode()))
    else:
        csv_path.write_text(text)
    cal = {
        "type": "calibration",
        "rsu_id": RSU,
        "seq": 0,
        "ts": HOUR * 3600.0,
        "calib_version": 3,
        "f_px": 300.0,
        "camera_height_m": 8.0,
        "tilt_deg": 15.0,
        "roll_deg": 0.0,
        "R": CAMERA.R.tolist(),
        "T": CAMERA.T.tolist(),
    }
    (root / RSU / CALIBRATION_FILE).write_text(json.dumps(cal) + "\n")
    return root


def totals(snapshots: list[dict]) -> dict[str, int]:
    objs = [o for s in snapshots for o in s["objects"]]
    return {"rows": len(objs), "positioned": sum("x_m" in o for o in objs)}


# ---- end to end on real frames ------------------------------------------------------------


def test_untouched_archive_agrees_fully(tmp_path: Path, snapshots, detector) -> None:
    root = build_archive(tmp_path, snapshots)
    rep = validate(root, RSU, HOUR_LABEL, detector=detector)
    t = totals(snapshots)
    assert rep["snapshots"] == rep["snapshots_with_rows"] == len(FRAMES)
    assert rep["rows"] == rep["detections"] == t["rows"]
    assert rep["rows_positioned"] == rep["matched"] == t["positioned"]
    assert rep["count_equal_frac"] == 1.0 and rep["count_diff_sum"] == 0
    assert rep["rows_matched_frac"] == rep["detections_matched_frac"] == 1.0
    assert rep["position_agree_frac"] == 1.0 and rep["class_agree_frac"] == 1.0
    # Rows are stored to the millimetre: sub-pixel and sub-centimetre differences only.
    assert rep["px_diff_p90"] < 0.5
    assert rep["m_diff_p90"] < 0.01
    assert rep["calib_versions"] == [3]


def test_gzipped_hour_gives_the_same_report(tmp_path: Path, snapshots, detector) -> None:
    plain = validate(build_archive(tmp_path / "a", snapshots), RSU, HOUR, detector=detector)
    gz = validate(build_archive(tmp_path / "b", snapshots, gz=True), RSU, HOUR, detector=detector)
    assert gz["row_files"][0].endswith(".csv.gz")
    for key in ("rows", "matched", "count_equal_frac", "position_agree_frac", "px_diff_p90"):
        assert gz[key] == plain[key]


def test_dropped_rows_show_as_count_and_match_differences(
    tmp_path: Path, snapshots, detector
) -> None:
    def drop_first_positioned(k: int, objects: list[dict]) -> list[dict]:
        if k % 2:
            return objects
        i = next((j for j, o in enumerate(objects) if "x_m" in o), None)
        return objects if i is None else objects[:i] + objects[i + 1 :]

    dropped = sum(
        any("x_m" in o for o in s["objects"]) for k, s in enumerate(snapshots) if k % 2 == 0
    )
    assert dropped >= 2
    rep = validate(
        build_archive(tmp_path, snapshots, drop_first_positioned), RSU, HOUR, detector=detector
    )
    t = totals(snapshots)
    assert rep["count_diff_sum"] == dropped  # detections − rows
    assert rep["count_equal_frac"] == pytest.approx(1 - dropped / len(FRAMES))
    assert rep["matched"] == t["positioned"] - dropped
    assert rep["rows_matched_frac"] == 1.0  # every remaining row still finds its box
    assert rep["detections_matched_frac"] == pytest.approx(
        (t["positioned"] - dropped) / t["positioned"]
    )
    per = [d["count_diff"] for d in rep["snapshots_detail"]]
    assert per == [
        int(k % 2 == 0 and any("x_m" in o for o in s["objects"])) for k, s in enumerate(snapshots)
    ]


def _shift(dx: float, axis: str = "x_m") -> Callable[[int, list[dict]], list[dict]]:
    def edit(_k: int, objects: list[dict]) -> list[dict]:
        return [{**o, axis: o[axis] + dx} if axis in o else o for o in objects]

    return edit


def test_rows_shifted_3m_disagree_in_position(tmp_path: Path, snapshots, detector) -> None:
    rep = validate(build_archive(tmp_path, snapshots, _shift(3.0)), RSU, HOUR, detector=detector)
    assert rep["count_equal_frac"] == 1.0  # counts are untouched
    assert rep["position_agree_frac"] == 0.0  # 3 m > the 2.5 m default tolerance
    # Pairs that still form (near the horizon 3 m is a few pixels) differ by the shift.
    for d in rep["snapshots_detail"]:
        if d["m_median"] is not None:
            assert d["m_median"] == pytest.approx(3.0, abs=0.01)
    assert rep["px_diff_median"] is None or rep["px_diff_median"] > 1.0


def test_small_shift_stays_within_tolerance(tmp_path: Path, snapshots, detector) -> None:
    # 1 m farther along the road: the footprint-centre-like offset of a real edge fix,
    # which projects inside the vehicle's box (a sideways metre can leave a near car's box).
    rep = validate(
        build_archive(tmp_path, snapshots, _shift(1.0, "y_m")), RSU, HOUR, detector=detector
    )
    assert rep["rows_matched_frac"] == 1.0
    assert rep["position_agree_frac"] == 1.0
    assert rep["m_diff_median"] == pytest.approx(1.0, abs=0.01)
    tight = validate(tmp_path, RSU, HOUR, detector=detector, tolerances=Tolerances(position_m=0.5))
    assert tight["position_agree_frac"] == 0.0


def test_frames_are_paired_within_the_ts_tolerance(tmp_path: Path, snapshots, detector) -> None:
    near = validate(
        build_archive(tmp_path / "near", snapshots, ts_offset=0.02), RSU, HOUR, detector=detector
    )
    assert near["snapshots_with_rows"] == len(FRAMES) and near["position_agree_frac"] == 1.0
    far = validate(
        build_archive(tmp_path / "far", snapshots, ts_offset=0.2), RSU, HOUR, detector=detector
    )
    assert far["snapshots_with_rows"] == 0 and far["rows"] == 0
    assert far["count_diff_sum"] == far["detections"] == totals(snapshots)["rows"]
    assert far["rows_matched_frac"] is None and far["detections_matched_frac"] == 0.0


def test_cli_json_report(tmp_path: Path, snapshots, model_path: Path) -> None:
    root = build_archive(tmp_path, snapshots)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "validate",
            "--archive",
            str(root),
            "--rsu",
            RSU,
            "--hour",
            HOUR_LABEL,
            "--detector",
            f"fastestdet:{model_path}",
            "--json",
            "--max-snapshots",
            "3",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["snapshots"] == 3 and rep["hour"] == HOUR_LABEL
    assert rep["count_equal_frac"] == 1.0 and rep["position_agree_frac"] == 1.0


def test_cli_text_report(tmp_path: Path, snapshots, model_path: Path, capsys) -> None:
    root = build_archive(tmp_path, snapshots)
    code = cli_main(
        [
            "validate",
            "--archive",
            str(root),
            "--rsu",
            RSU,
            "--hour",
            HOUR_LABEL,
            "--detector",
            f"fastestdet:{model_path}",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert f"validation of RSU {RSU} hour {HOUR_LABEL}" in out
    assert "position_agree_frac: 1" in out


# ---- error paths ------------------------------------------------------------------------


def _cli_error(argv: list[str], capsys) -> str:
    code = cli_main(["validate", *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    return err


def test_cli_missing_archive_or_hour_exits_2_naming_it(tmp_path: Path, snapshots, capsys) -> None:
    missing = tmp_path / "nowhere"
    err = _cli_error(["--archive", str(missing), "--rsu", RSU, "--hour", HOUR_LABEL], capsys)
    assert str(missing) in err
    root = build_archive(tmp_path / "a", snapshots)
    other = "T".join(hour_parts(HOUR + 1))
    err = _cli_error(["--archive", str(root), "--rsu", RSU, "--hour", other], capsys)
    assert other in err and "no snapshots" in err
    err = _cli_error(["--archive", str(root), "--rsu", "rsu-other", "--hour", HOUR_LABEL], capsys)
    assert "rsu-other" in err and RSU in err  # names the RSUs that exist
    err = _cli_error(["--archive", str(root), "--rsu", RSU, "--hour", "2026-01-06 8h"], capsys)
    assert "YYYY-MM-DDTHH" in err
    err = _cli_error(
        ["--archive", str(root), "--rsu", RSU, "--hour", HOUR_LABEL, "--detector", "motion"], capsys
    )
    assert "motion" in err and "video" in err


def test_snapshots_without_an_hour_file_or_calibration(tmp_path: Path, snapshots, capsys) -> None:
    root = build_archive(tmp_path, snapshots)
    date, hh = hour_parts(HOUR)
    (root / RSU / date / f"{hh}.csv").unlink()
    err = _cli_error(["--archive", str(root), "--rsu", RSU, "--hour", HOUR_LABEL], capsys)
    assert HOUR_LABEL in err and f"{hh}.csv" in err
    root = build_archive(tmp_path / "b", snapshots)
    (root / RSU / CALIBRATION_FILE).unlink()
    with pytest.raises(ValidationError, match="no calibration"):
        validate(root, RSU, HOUR, detector=object())


def test_plain_rsu_server_flags_still_parse() -> None:
    from server.cli import build_parser

    args = build_parser().parse_args(["--archive", "x", "--udp-port", "0"])
    assert args.archive == Path("x") and args.udp_port == 0


def test_validation_module_keeps_the_vision_runtime_out_until_called() -> None:
    code = (
        "import sys, server.cli, server.validate\n"
        "heavy = [m for m in ('cv2', 'onnxruntime', 'scipy', 'rsu.detect', 'rsu.localize',"
        " 'calibration.camera') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ""


# ---- pieces -----------------------------------------------------------------------------


def test_matching_is_a_global_assignment_gated_by_the_boxes() -> None:
    boxes = np.array([[0, 0, 20, 40], [18, 0, 38, 40], [100, 100, 110, 120]], float)
    # Bottom-centres: (10, 40), (28, 40), (105, 120). Row 0 is nearest box 1's bottom but a
    # greedy pick would leave row 1 (inside box 1 only) unpaired; the assignment does not.
    uv = np.array([[19, 38], [30, 30], [300, 300], [np.nan, np.nan]])
    r, d, px = match_rows_to_boxes(uv, boxes, box_margin=0.0)
    assert dict(zip(r.tolist(), d.tolist(), strict=True)) == {0: 0, 1: 1}
    assert px == pytest.approx([math.hypot(9, 2), math.hypot(2, 10)])
    # The gate grows with the margin: a point 3 px right of box 2 (width 10) needs > 0.3.
    uv2 = np.array([[113, 110]])
    assert len(match_rows_to_boxes(uv2, boxes, 0.25)[0]) == 0
    assert match_rows_to_boxes(uv2, boxes, 0.35)[1].tolist() == [2]


def test_parse_hour_and_frame_pairing() -> None:
    assert parse_hour(HOUR_LABEL) == HOUR
    assert parse_hour(HOUR_LABEL.replace("T", " ")) == HOUR
    for bad in ("2026-02-30T08", "2026-01-06T24", "2026-01-06", "yesterday"):
        with pytest.raises(ValidationError, match=r"YYYY-MM-DDTHH|valid UTC"):
            parse_hour(bad)
    from server.validate import ArchivedRows

    rows = ArchivedRows(
        ts=np.array([10.0, 10.0, 10.04, 11.0]),
        xy=np.zeros((4, 2)),
        cls=np.array(["car"] * 4),
        ids=np.arange(4),
    )
    assert rows_at(rows, 10.01, 0.05)[1].tolist() == [0, 1]
    assert rows_at(rows, 10.03, 0.05)[1].tolist() == [2]
    assert rows_at(rows, 10.5, 0.05)[0] is None


def test_calibration_in_effect_at_the_snapshot() -> None:
    cals = [
        {"ts": 200.0, "calib_version": 2},
        {"ts": 100.0, "calib_version": 1},
        {"calib_version": 9},
    ]
    assert select_calibration(cals, 150.0)["calib_version"] == 1
    assert select_calibration(cals, 250.0)["calib_version"] == 2
    assert select_calibration(cals, 50.0)["calib_version"] == 1  # none earlier: the oldest


def test_camera_from_pose_fields_matches_r_t(tmp_path: Path) -> None:
    from server.validate import camera_from_calibration

    pose = {"f_px": 300.0, "camera_height_m": 8.0, "tilt_deg": 15.0, "roll_deg": 0.0}
    cam = camera_from_calibration(pose, (320, 240))
    np.testing.assert_allclose(cam.R, CAMERA.R, atol=1e-12)
    np.testing.assert_allclose(cam.T, CAMERA.T, atol=1e-12)
    # Calibrated at 640×480, snapshot at 320×240: intrinsics scale by one half.
    big = camera_from_calibration({**pose, "f_px": 600.0, "image_size": [640, 480]}, (320, 240))
    assert (big.f, big.cx, big.cy) == (300.0, 160.0, 120.0)
    with pytest.raises(ValidationError, match="calibration version"):
        camera_from_calibration({"f_px": 300.0}, (320, 240))


class FixedBoxes:
    """A stand-in detector: the same boxes on every frame (no model needed)."""

    name = "fixed"

    def __init__(self, boxes: list[list[float]]) -> None:
        self.boxes = boxes

    def detect(self, frame: np.ndarray):
        from rsu.detections import Detections

        n = len(self.boxes)
        return Detections(np.array(self.boxes).reshape(n, 4), np.full(n, 0.9), np.zeros(n))


def test_a_snapshot_at_the_hour_end_pairs_with_rows_of_the_next_hour(tmp_path: Path) -> None:
    import cv2

    from rsu.localize import box_ground_points

    boxes = [[140.0, 150.0, 180.0, 190.0], [20.0, 100.0, 60.0, 130.0]]
    ground = box_ground_points(CAMERA, np.array(boxes))
    ts = (HOUR + 1) * 3600 - 0.01  # snapshot in HOUR, its frame's rows 20 ms later
    date, hh = hour_parts(HOUR)
    day = tmp_path / RSU / date
    (day / "images").mkdir(parents=True)
    ok, jpg = cv2.imencode(".jpg", np.zeros((240, 320, 3), np.uint8))
    assert ok
    (day / "images" / f"{ts:.3f}.jpg").write_bytes(jpg.tobytes())
    (day / f"{hh}.csv").write_text(",".join(OBJECT_COLUMNS) + "\n")  # the hour had no rows
    next_date, next_hh = hour_parts(HOUR + 1)
    (tmp_path / RSU / next_date).mkdir(exist_ok=True)
    objects = [
        {"id": 1, "class": "car", "conf": 0.8, "x_m": ground[0, 0], "y_m": ground[0, 1]},
        {"id": 2, "class": "car", "conf": 0.8},  # no ground fix yet: counted, never paired
    ]
    msg = ObjectsMessage.model_validate(
        {
            "type": "objects",
            "rsu_id": RSU,
            "seq": 1,
            "ts": ts + 0.02,
            "frame": 7,
            "objects": objects,
        }
    )
    (tmp_path / RSU / next_date / f"{next_hh}.csv").write_text(
        ",".join(OBJECT_COLUMNS) + "\n" + object_rows(msg)
    )
    cal = {
        "ts": ts - 1,
        "calib_version": 1,
        "f_px": 300.0,
        "camera_height_m": 8.0,
        "tilt_deg": 15.0,
        "roll_deg": 0.0,
    }
    (tmp_path / RSU / CALIBRATION_FILE).write_text(json.dumps(cal) + "\n")
    rep = validate(tmp_path, RSU, HOUR, detector=FixedBoxes(boxes))
    assert len(rep["row_files"]) == 2 and rep["row_files"][1].endswith(f"{next_hh}.csv")
    assert (rep["rows"], rep["rows_positioned"], rep["detections"]) == (2, 1, 2)
    assert rep["count_equal_frac"] == 1.0 and rep["matched"] == 1
    assert rep["rows_matched_frac"] == 1.0 and rep["detections_matched_frac"] == 0.5
    assert rep["m_diff_median"] < 0.01 and rep["detector"] == "fixed"
    assert rep["snapshots_detail"][0]["frame_ts"] == pytest.approx(ts + 0.02, abs=1e-3)
