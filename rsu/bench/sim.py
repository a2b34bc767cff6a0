"""``rsu bench sim``: simulator throughput — rendered frames/s (with truth) and crops/s.

Rows: the typical scene (``highway``: 1280×720, day, sensor noise, shadows, ~15 road users
in view), the heavy-nuisance scene (``highway_night_rain``: night, rain, fog, sway, motion
blur, JPEG, lens distortion), the intersection, and training crops at 96 px. Single
process, single thread. Wall-clock rates depend on how loaded the machine is, so the rate
per CPU-second of this process and the load average are reported beside them.
"""

from __future__ import annotations

import argparse
import os
import time

from rsu.bench.report import emit, format_table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulator: rendered frames/s and crops/s")
    p.add_argument("--frames", type=int, default=60, help="frames per scene")
    p.add_argument("--crops", type=int, default=300, help="crops to time")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def _scene(name: str, frames: int) -> dict[str, object]:
    from rsu.sim.scenario import load_scenario
    from rsu.sim.simulation import Simulation

    t0 = time.perf_counter()
    sim = Simulation(load_scenario(name), seed=0)
    build = time.perf_counter() - t0
    start = min(10.0, sim.scenario.duration / 3)
    sim.render_at(start)  # warm caches (meshes, background)
    n_users = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(frames):
        _, truth = sim.render_at(start + k / sim.fps)
        n_users += sum(u.box is not None for u in truth.users)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    w, h = sim.size
    return {"case": name, "size": f"{w}x{h}", "per_s": frames / dt, "per_cpu_s": frames / dc,
            "unit": "frames", "users_in_view": n_users / frames, "setup_s": build}


def run(args: argparse.Namespace) -> int:
    from rsu.sim.crops import iter_crops

    rows = [_scene(n, args.frames) for n in ("highway", "highway_night_rain", "intersection")]
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in iter_crops(args.crops, seed=0, size=96):
        pass
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    rows.append({"case": "crops", "size": "96x96", "per_s": args.crops / dt,
                 "per_cpu_s": args.crops / dc, "unit": "crops", "users_in_view": 1.0,
                 "setup_s": 0.0})
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    result = {"benchmark": "sim", "goal_fps": 15.0, "cpu_count": os.cpu_count(),
              "load_avg_1min": load, "rows": rows}
    table = format_table(rows, ["case", "size", "per_s", "per_cpu_s", "unit", "users_in_view",
                                "setup_s"])
    table += (f"\n(per_s: wall clock, per_cpu_s: per CPU-second of this process; goal >= 15 "
              f"frames/s for the typical scene; 1-min load average {load:.2f} on "
              f"{os.cpu_count()} cores)")
    emit(result, table, args.json)
    return 0
