"""``rsu demo``: the whole stack on the built-in simulated scene (DESIGN.md CLI contract)."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo", help="run the whole stack (edge, self-calibration, server) on a simulated scene"
    )
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help="simulated seconds of traffic (default 60)")
    p.add_argument("--scenario", default="intersection", help="built-in scenario or YAML file")
    p.add_argument("--seed", type=int, default=0, help="simulation seed")
    p.add_argument("--detector", metavar="KIND[:MODEL]", default=None,
                   help="detector (default motion; centernet = the shipped simulator-trained net)")
    p.add_argument("--score-after", type=float, default=0.0, metavar="S",
                   help="score positions, speeds and conflicts from simulated second S on "
                        "(the self-calibration settling before; default 0: all)")
    p.add_argument("--every-frame", action="store_true",
                   help="process every frame as fast as the machine goes instead of "
                        "following the clock and skipping frames like a live camera: the "
                        "same figures on every run (the self-calibration refines inline, "
                        "at simulated time), in more or less than --duration")
    p.add_argument("--true-camera", action="store_true",
                   help="use the simulator's true camera as a fixed calibration instead of "
                        "self-calibrating: the errors left are the detector's, tracker's, "
                        "keypoints' and safety stage's alone (calibration errors 0)")
    p.add_argument("--keep", metavar="DIR", help="keep the archive and edge store in DIR")
    p.add_argument("--report", metavar="DIR",
                   help="write the scoring's evidence to DIR as CSV: each true conflict "
                        "(found, else why not), each pair warning (right or false), each "
                        "matched object-frame (position and speed against the truth)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def _fmt(v: Any, unit: str = "", digits: int = 2) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}f}{unit}"
    return f"{v}{unit}"


def run(args: argparse.Namespace) -> int:
    from rsu.cli.main import CliError, emit_json
    from rsu.demo import run_demo

    if not 1.0 <= args.duration <= 3600.0:
        raise CliError(f"--duration must be within 1..3600 s, got {args.duration}")
    if not 0.0 <= args.score_after < args.duration:
        raise CliError(f"--score-after must be within 0..duration ({args.duration:g} s), "
                       f"got {args.score_after}")
    s = run_demo(args.duration, scenario=args.scenario, seed=args.seed, workdir=args.keep,
                 detector=args.detector, score_after_s=args.score_after,
                 realtime=not args.every_frame, true_camera=args.true_camera,
                 report_dir=args.report)
    if args.json:
        emit_json(s)
        return 0
    c = s["conflicts"]
    rows = [
        ("frames processed / skipped", f"{s['frames_processed']} / {s['frames_skipped']}"),
        ("wall time", _fmt(s["wall_s"], " s", 1)),
        ("calibrated (version, vehicles)",
         f"{s['calibrated']} (v{s['calib_version']}, {s['calibration_vehicles']})"
         if s.get("camera") != "true" else "the simulator's true camera (--true-camera)"),
        ("focal length error", _fmt(s["f_error_pct"], " %")),
        ("camera height error", _fmt(s["height_error_pct"], " %")),
        ("tilt / roll error",
         f"{_fmt(s['tilt_error_deg'], ' deg')} / {_fmt(s['roll_error_deg'], ' deg')}"),
        ("position RMSE (<= 60 m)", _fmt(s["position_rmse_m"], " m")),
        ("speed MAE (all / <= 60 m)", f"{_fmt(s['speed_mae_kmh'], ' km/h')} / "
                                      f"{_fmt(s['speed_mae_kmh_within_range'], ' km/h')}"),
        ("detection recall / ID switches", f"{_fmt(s['detection_recall'])} / "
                                           f"{s['id_switches']} ({s['truth_users_tracked']} "
                                           f"users tracked)"),
        ("class accuracy (matched users)", _fmt(s.get("class_accuracy"))),
        ("conflicts TTC<3s found", f"{c['found']} of {c['true_conflicts']} "
                                   f"(recall {_fmt(c['recall'])}, precision "
                                   f"{_fmt(c['precision'])}; {c['hidden_conflicts']} "
                                   f"with a hidden road user not counted)"),
        ("found conflicts warned in time", f"{c['found_before_min']} of {c['found']} by the "
                                           f"closest moment (median lead "
                                           f"{_fmt(c['median_lead_s'], ' s', 1)})"),
        ("missed conflicts by cause", ", ".join(
            f"{k.replace('_', ' ')} {v}" for k, v in c["missed_by_cause"].items())),
        ("objects sent / received", f"{s['objects_sent']} / {s['objects_received']}"),
        ("warnings sent / received", f"{s['warnings_sent']} / {s['warnings_received']}"),
        ("archive files", str(len(s["archive_files"]))),
        ("latency p99 (frame -> publish)", _fmt(s["latency_p99_ms"], " ms", 1)),
    ]
    if s.get("report_files"):
        rows.append(("report (CSV)", ", ".join(s["report_files"])))
    width = max(len(r[0]) for r in rows)
    scored = (f", scored from {s['score_after_s']:.0f} s" if s["score_after_s"] else "")
    scored += "" if s.get("realtime", True) else ", every frame"
    sys.stdout.write(f"rsu demo: {s['scenario']}, {s['duration_s']:.0f} s of simulated traffic, "
                     f"detector {s['detector']}{scored}\n")
    for name, value in rows:
        sys.stdout.write(f"  {name.ljust(width)}  {value}\n")
    return 0
