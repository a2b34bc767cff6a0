"""``rsu bench calibration``: self-calibration from vehicles on synthetic traffic.

For each camera of the acceptance sweep (5-12 m high, 10-30° tilt, 640×480 to 1920×1080,
including the source report's Table 5-5 camera) it generates 100 vehicles
(:mod:`calibration.selfcal.synth`: 1.5 px keypoint noise, 3 % outlier keypoints, 4 %
size spread, self-occlusion, image clipping; each vehicle tracked for up to ``--frames``
frames ``--frame-dt`` apart: 12 × 0.25 s by default, 3 s of its pass), feeds them one by
one to the :class:`~calibration.selfcal.SelfCalibrator`, and records the errors against vehicle
count. The baseline is the source report's method on the same data (a Tsai camera per
vehicle, averaged; :mod:`calibration.selfcal.baseline`). Timings: ``update`` per
observation, the incremental refinement and a full refinement of the 100-vehicle window.

The acceptance goal (issue 2): at 100 vehicles f and height within 1 %, tilt and roll
within 0.3°; update ≤ 5 ms; full refinement ≤ 1 s.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

#: (name, f px, height m, tilt deg, roll deg, W, H). The seed camera: Table 5-5 ground truth
#: f 371 px, height 38.7 ft, R giving tilt 28.2° and roll 1.9°; the report does not state
#: the image size, 640×480 is assumed (f = 371 px is then an 82° horizontal field of view).
CAMERAS: tuple[tuple[str, float, float, float, float, int, int], ...] = (
    ("seed-5-5", 371.0, 11.80, 28.2, 1.9, 640, 480),
    ("low-flat-vga", 520.0, 5.0, 10.0, 0.0, 640, 480),
    ("low-steep-hd", 1400.0, 5.0, 30.0, -1.0, 1920, 1080),
    ("high-flat-hd", 2000.0, 12.0, 10.0, 1.5, 1920, 1080),
    ("mid-720p", 900.0, 8.0, 20.0, 2.0, 1280, 720),
    ("high-steep-vga", 600.0, 12.0, 30.0, -1.5, 640, 480),
    ("mid-flat-720p", 1100.0, 6.5, 14.0, 0.5, 1280, 720),
    ("high-mid-hd", 1600.0, 10.0, 22.0, -2.0, 1920, 1080),
)
QUICK_CAMERAS = ("seed-5-5", "low-steep-hd", "high-flat-hd")
CHECKPOINTS = (5, 10, 20, 30, 50, 75, 100)
GOAL_REL_PCT = 1.0
GOAL_ANGLE_DEG = 0.3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibration", help="self-calibration from vehicles (synthetic)")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument("--plot", metavar="OUT.png", help="write the convergence plot")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--quick", action="store_true", help="only 3 cameras (seed, 5 m 1080p, 12 m 1080p)"
    )
    p.add_argument("--vehicles", type=int, default=100, help="vehicles per camera")
    p.add_argument("--frames", type=int, default=12, help="frames per track, at most (default 12)")
    p.add_argument(
        "--frame-dt", type=float, default=0.25, help="s between a track's frames (default 0.25)"
    )
    p.set_defaults(func=cmd_bench)


def _errors(est: Any, truth: tuple[float, float, float, float]) -> dict[str, float]:
    f, h, t, r = truth
    return {
        "f_err_pct": 100.0 * (est["f_px"] / f - 1.0),
        "h_err_pct": 100.0 * (est["camera_height_m"] / h - 1.0),
        "tilt_err_deg": est["tilt_deg"] - t,
        "roll_err_deg": est["roll_deg"] - r,
    }


def _passes(err: dict[str, float]) -> bool:
    return bool(
        abs(err["f_err_pct"]) <= GOAL_REL_PCT
        and abs(err["h_err_pct"]) <= GOAL_REL_PCT
        and abs(err["tilt_err_deg"]) <= GOAL_ANGLE_DEG
        and abs(err["roll_err_deg"]) <= GOAL_ANGLE_DEG
    )


def run_camera(
    spec: tuple[str, float, float, float, float, int, int],
    *,
    seed: int,
    n_vehicles: int,
    frames: int,
    frame_dt: float = 0.25,
    baseline: bool = True,
) -> dict[str, Any]:
    """One camera: convergence of the self-calibrator (and the baseline) vs vehicles."""
    from calibration.selfcal import SelfCalConfig, SelfCalibrator
    from calibration.selfcal.baseline import average_cameras, baseline_cameras
    from calibration.selfcal.synth import SynthConfig, generate_scene, synth_camera

    name, f, h, tilt, roll, w, hh = spec
    truth = (f, h, tilt, roll)
    cam = synth_camera(f, h, tilt, roll, (w, hh))
    scene = generate_scene(
        cam,
        SynthConfig(n_vehicles=n_vehicles, frames_per_track=frames, frame_dt=frame_dt),
        seed=seed,
    )
    config = SelfCalConfig(max_obs_per_track=frames, min_track_dt=0.8 * frame_dt)
    cal = SelfCalibrator((w, hh), config=config)
    checkpoints = [c for c in CHECKPOINTS if c < n_vehicles] + [n_vehicles]
    update_s: list[float] = []
    update_cpu_s: list[float] = []  # CPU time: excludes preemption on a shared machine
    refine_s: dict[int, float] = {}
    conv: list[dict[str, Any]] = []
    seen: list[int] = []
    obs_by_track: dict[int, list[Any]] = {}
    for o in scene.observations:
        obs_by_track.setdefault(o.track_id, []).append(o)
    order = list(obs_by_track)
    for k, tid in enumerate(order, start=1):
        for o in obs_by_track[tid]:
            t0 = time.perf_counter()
            c0 = time.thread_time()
            cal.update(o)
            update_s.append(time.perf_counter() - t0)
            update_cpu_s.append(time.thread_time() - c0)
        seen.append(tid)
        if k in checkpoints:
            t0 = time.perf_counter()
            est = cal.refine()
            refine_s[k] = time.perf_counter() - t0
            row: dict[str, Any] = {"n_vehicles": k}
            if est is not None:
                row.update(_errors(est.to_json(), truth))
                row["converged"] = est.converged
                row["std_f_pct"] = 100.0 * float(est.std[0]) / est.f
                row["std_h_pct"] = 100.0 * float(est.std[1]) / est.height
            conv.append(row)
    final = cal.estimate(refine=False)
    t0 = time.perf_counter()
    c0 = time.process_time()
    cal.refine(full=True)
    full_s = time.perf_counter() - t0
    full_cpu_s = time.process_time() - c0
    result: dict[str, Any] = {
        "camera": name,
        "f_px": f,
        "height_m": h,
        "tilt_deg": tilt,
        "roll_deg": roll,
        "image": f"{w}x{hh}",
        "n_observations": len(scene.observations),
        "convergence": conv,
        "update_ms_median": 1e3 * float(np.median(update_s)),
        "update_ms_p99": 1e3 * float(np.percentile(update_s, 99)),
        "update_ms_max": 1e3 * float(np.max(update_s)),
        "update_cpu_ms_p99": 1e3 * float(np.percentile(update_cpu_s, 99)),
        "update_cpu_ms_max": 1e3 * float(np.max(update_cpu_s)),
        "refine_incremental_s": refine_s.get(n_vehicles, math.nan),
        "refine_first_s": refine_s.get(checkpoints[0], math.nan),
        "refine_full_s": full_s,
        "refine_full_cpu_s": full_cpu_s,
        "calib_versions": cal.version,
    }
    if final is not None:
        err = _errors(final.to_json(), truth)
        result.update(err)
        result["pass"] = _passes(err)
        result["converged"] = final.converged
        result["n_vehicles_used"] = final.n_vehicles
    else:
        result["pass"] = False
    if baseline:
        per = baseline_cameras(scene.observations, (w, hh))
        base_conv = []
        tids = {c.track_id: c for c in per}
        for k in checkpoints:
            sub = [tids[t] for t in order[:k] if t in tids]
            avg = average_cameras(sub)
            row = {"n_vehicles": k, "n_solved": avg["n_vehicles"]}
            if sub:
                row.update(_errors(avg, truth))
                med = {
                    "f_px": float(np.median([c.f for c in sub])),
                    "camera_height_m": float(np.median([c.height for c in sub])),
                    "tilt_deg": math.degrees(float(np.median([c.tilt for c in sub]))),
                    "roll_deg": math.degrees(float(np.median([c.roll for c in sub]))),
                }
                row.update({f"median_{a}": b for a, b in _errors(med, truth).items()})
            base_conv.append(row)
        result["baseline"] = base_conv
    return result


def _fmt(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return "nan"
    return v


def _clean(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats become None (the JSON output forbids NaN)."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _plot(results: list[dict[str, Any]], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = (
        ("f_err_pct", "|f error| %", GOAL_REL_PCT),
        ("h_err_pct", "|height error| %", GOAL_REL_PCT),
        ("tilt_err_deg", "|tilt error| °", GOAL_ANGLE_DEG),
        ("roll_err_deg", "|roll error| °", GOAL_ANGLE_DEG),
    )
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for ax, (key, label, goal) in zip(axes.ravel(), keys, strict=True):
        for res in results:
            xs = [r["n_vehicles"] for r in res["convergence"] if key in r]
            ys = [abs(r[key]) for r in res["convergence"] if key in r]
            ax.plot(xs, ys, "-o", ms=3, lw=1, label=res["camera"])
            if "baseline" in res:
                bx = [r["n_vehicles"] for r in res["baseline"] if f"median_{key}" in r]
                by = [abs(r[f"median_{key}"]) for r in res["baseline"] if f"median_{key}" in r]
                ax.plot(bx, by, ":", lw=0.8, color="grey")
        ax.axhline(goal, color="red", lw=1, ls="--")
        ax.set_yscale("log")
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("vehicles")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(
        "Self-calibration error vs vehicles (solid; grey dotted: per-vehicle Tsai baseline, "
        "median; red: goal)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cmd_bench(args: argparse.Namespace) -> int:
    from rsu.bench.report import emit, format_table
    from rsu.errors import InputError

    if args.vehicles < 5:
        raise InputError(f"--vehicles: need at least 5, got {args.vehicles}")
    if args.frames < 1:
        raise InputError(f"--frames: must be >= 1, got {args.frames}")
    if not (math.isfinite(args.frame_dt) and args.frame_dt > 0):
        raise InputError(f"--frame-dt: must be a positive number, got {args.frame_dt}")
    specs = [c for c in CAMERAS if not args.quick or c[0] in QUICK_CAMERAS]
    results = []
    for i, spec in enumerate(specs):
        log.info("camera %s", spec[0])
        results.append(
            run_camera(
                spec,
                seed=args.seed + i,
                n_vehicles=args.vehicles,
                frames=args.frames,
                frame_dt=args.frame_dt,
            )
        )
    summary_cols = [
        "camera",
        "image",
        "f_px",
        "height_m",
        "tilt_deg",
        "roll_deg",
        "f_err_pct",
        "h_err_pct",
        "tilt_err_deg",
        "roll_err_deg",
        "pass",
        "converged",
        "base_f_err_pct",
        "base_h_err_pct",
        "base_tilt_err_deg",
        "base_roll_err_deg",
    ]
    rows = []
    for res in results:
        row = {k: _fmt(res.get(k, "")) for k in summary_cols}
        if res.get("baseline"):
            last = res["baseline"][-1]
            for k in ("f_err_pct", "h_err_pct", "tilt_err_deg", "roll_err_deg"):
                row[f"base_{k}"] = _fmt(last.get(k, math.nan))
        rows.append(row)
    conv_rows = []
    n_list = sorted({r["n_vehicles"] for res in results for r in res["convergence"]})
    for n in n_list:
        row: dict[str, Any] = {"n_vehicles": n}
        for key in ("f_err_pct", "h_err_pct", "tilt_err_deg", "roll_err_deg"):
            vals = [
                abs(r[key])
                for res in results
                for r in res["convergence"]
                if r["n_vehicles"] == n and key in r
            ]
            row[f"max|{key}|"] = max(vals) if vals else math.nan
            bvals = [
                abs(r[f"median_{key}"])
                for res in results
                for r in res.get("baseline", [])
                if r["n_vehicles"] == n and f"median_{key}" in r
            ]
            row[f"base_med|{key}|"] = float(np.median(bvals)) if bvals else math.nan
        row["n_pass"] = sum(
            1
            for res in results
            for r in res["convergence"]
            if r["n_vehicles"] == n and "f_err_pct" in r and _passes(r)
        )
        conv_rows.append({k: _fmt(v) for k, v in row.items()})
    timing_cols = [
        "camera",
        "n_observations",
        "update_ms_median",
        "update_ms_p99",
        "update_ms_max",
        "update_cpu_ms_p99",
        "update_cpu_ms_max",
        "refine_first_s",
        "refine_incremental_s",
        "refine_full_s",
        "refine_full_cpu_s",
        "calib_versions",
    ]
    timing = [{k: _fmt(res[k]) for k in timing_cols} for res in results]
    all_pass = all(res["pass"] for res in results)
    doc = {
        "goal": {
            "f_rel_pct": GOAL_REL_PCT,
            "height_rel_pct": GOAL_REL_PCT,
            "tilt_deg": GOAL_ANGLE_DEG,
            "roll_deg": GOAL_ANGLE_DEG,
            "update_ms": 5.0,
            "refine_full_s": 1.0,
        },
        "seed": args.seed,
        "vehicles": args.vehicles,
        "frames_per_track": args.frames,
        "frame_dt_s": args.frame_dt,
        "all_pass": all_pass,
        "cameras": results,
        "summary": rows,
        "convergence": conv_rows,
        "timing": timing,
    }
    table = "\n\n".join(
        [
            f"Self-calibration, {args.vehicles} vehicles per camera (errors at the end; "
            "base_* = per-vehicle Tsai averaged, the seed's method):",
            format_table(rows, summary_cols),
            "Convergence vs vehicles (max over cameras; base_med = median over cameras of the "
            "baseline's median-of-vehicles error):",
            format_table(conv_rows),
            "Timing (wall s / ms on this machine; *_cpu_* = CPU time of this process, which "
            "excludes preemption by other load; refine_first includes the bootstrap grid):",
            format_table(timing, timing_cols),
            f"all cameras within goal: {all_pass}",
        ]
    )
    if args.plot:
        _plot(results, args.plot)
    emit(_clean(doc), table, args.json)
    return 0
