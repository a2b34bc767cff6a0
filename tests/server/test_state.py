"""Live state: rates over the sliding window, newest objects, warnings, calibration."""

from __future__ import annotations

from rsu import messages as m
from server.state import LiveState

T = 1_765_620_000.0


def test_rates_latest_objects_and_calibration_history() -> None:
    now = [T]
    s = LiveState(lambda: now[0])
    for k in range(20):  # 2 messages/s of 5 records for 10 s
        now[0] = T + k * 0.5
        s.update(
            m.ObjectsMessage(
                rsu_id="a",
                seq=k,
                ts=T + k * 0.5,
                frame=k,
                objects=[m.ObjectRecord(id=i, cls="car", conf=1.0, x_m=i, y_m=k) for i in range(5)],
            ),
            5,
        )
    # An older frame arriving late does not replace the newest positions.
    s.update(m.ObjectsMessage(rsu_id="a", seq=99, ts=T, frame=0, objects=[]), 0)
    snap = s.snapshot("a")
    assert snap["messages"]["objects"] == 21 and snap["records"] == 100
    assert abs(snap["message_rate_hz"] - 21 / 9.5) < 1e-2
    assert s.live("a")["objects"]["seq"] == 19
    for v in (1, 2):
        s.update(
            m.CalibrationMessage(
                rsu_id="a", seq=v, ts=T, calib_version=v, f_px=800.0 + v, n_vehicles=10 * v
            ),
            0,
        )
    live = s.live("a")
    assert live["calibration"]["calib_version"] == 2
    assert [p["n_vehicles"] for p in live["calibration_history"]] == [10, 20]
    assert s.snapshot("nobody") is None and s.rsu_ids() == ["a"]


def test_warnings_are_kept_with_their_frame_time() -> None:
    s = LiveState(lambda: T)
    s.update(
        m.WarningsMessage(
            rsu_id="b",
            seq=3,
            ts=T - 2,
            warnings=[m.WarningRecord(kind="wrong_way", severity="warning", objects=[7])],
        ),
        1,
    )
    (w,) = s.live("b")["warnings"]
    assert (w["kind"], w["ts"], w["seq"], w["objects"]) == ("wrong_way", T - 2, 3, [7])
