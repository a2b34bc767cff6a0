"""The simulator's API: ``Simulation(scenario, seed).frames()`` → (t, BGR image, FrameTruth).

At construction the whole scenario is simulated (traffic is cheap next to rendering), the
designed conflicts are solved for, and the true conflicts (TTC/PET, see
:mod:`rsu.sim.truth`) are computed from the trajectories. Frames are rendered on demand.
The world frame is the scene frame of the scenario's camera (origin on the ground below
it, y along the optical axis), which is what the pipeline's localisation estimates; latitude
and longitude come from :class:`calibration.geo.GeoReference`.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.camera import Camera
from calibration.geo import GeoReference
from calibration.templates import SHAPES
from rsu.errors import ConfigError
from rsu.sim import render as rd
from rsu.sim.crops import random_paint
from rsu.sim.ground import GroundTexture, paint_layout
from rsu.sim.layouts import Lane, Layout, build_layout
from rsu.sim.layouts import Path as LanePath
from rsu.sim.meshes import pedestrian_mesh, vehicle_mesh
from rsu.sim.scenario import Scenario, load_scenario
from rsu.sim.traffic import Agent, Event, Track, TrafficSim
from rsu.sim.truth import Conflict, FrameTruth, RoadUserTruth, find_conflicts, min_ttc, pet
from rsu.sim.visibility import keypoint_visibility

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
_SUBSTEPS = 1  # simulation steps per frame (IDM is stable and smooth at 1/30 s)


class Simulation:
    """A scenario, simulated and ready to render.

    Args:
        scenario: validated scenario, or a built-in name / YAML path.
        seed: seeds demand, sizes, paints, textures and noise; equal seeds give equal runs.
        start_epoch: UTC epoch seconds of t = 0 (``FrameTruth.ts = start_epoch + t``); a fixed
            default keeps runs reproducible.
        with_conflicts: find the true conflicts (False leaves :attr:`conflicts` empty and
            saves a third of the set-up time, for frame generators).

    Attributes:
        camera: the nominal camera (sway is applied per frame on top).
        tracks: trajectories by road-user id.
        conflicts: true conflicts (TTC < 5 s, PET < 3 s), sorted.
        designed: for each designed conflict, the target and the achieved value.
    """

    def __init__(self, scenario: Scenario | str | Path, seed: int = 0,
                 start_epoch: float = 1767225600.0, *, with_conflicts: bool = True) -> None:
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        self.scenario = scenario
        self.seed = seed
        self.start_epoch = float(start_epoch)
        self.camera = scenario.camera.camera()
        self.size = tuple(scenario.camera.image_size)
        self.fps = scenario.fps
        self.dt = 1.0 / (scenario.fps * _SUBSTEPS)
        self.geo = GeoReference.from_camera_position(
            scenario.camera.lat, scenario.camera.lon, scenario.camera.azimuth_deg
        )
        np.random.default_rng(seed)
        spec = scenario.layout
        self.layout = _with_reversed_lanes(
            build_layout(spec.kind, **spec.params).transformed(spec.origin, spec.rotation_deg),
            scenario,
        )
        self.agents = self._make_agents(np.random.default_rng((seed, 1)))
        self._solve_designs()
        self.tracks = TrafficSim(self.layout, self.agents, scenario.duration, self.dt,
                                 np.random.default_rng((seed, 2)),
                                 scenario.traffic.auto_lane_change).run()
        # The pairwise conflict search is a third of the set-up time; frame generators for
        # detector training do not need it.
        self.conflicts: list[Conflict] = (
            find_conflicts(self.tracks, self.dt) if with_conflicts else []
        )
        self.designed = self._designed_report()
        self.ground: GroundTexture = paint_layout(self.layout, np.random.default_rng((seed, 3)))
        self._bg_cache: tuple[NDArray[np.uint8], NDArray[np.float32]] | None = None
        self._skyline = _skyline_params(np.random.default_rng((seed, 4)))
        self._noise_rng_seed = (seed, 5)
        self._noise: rd.NoiseBank | None = None
        self._rain: list[NDArray[np.uint8]] | None = None
        r = scenario.render
        self.lighting = (
            rd.Lighting(sun=np.array([0.0, 0.0, 1.0]), ambient=0.12, diffuse=0.0, night=True,
                        sky_bgr=(50.0, 30.0, 25.0))
            if r.night
            else rd.Lighting.from_angles(r.sun_elevation_deg, r.sun_azimuth_deg)
        )

    # --- agents ------------------------------------------------------------------------
    def _make_agents(self, rng: np.random.Generator) -> list[Agent]:
        sc = self.scenario
        agents: list[Agent] = []
        classes = list(sc.traffic.classes)
        p = np.array([sc.traffic.classes[c] for c in classes], dtype=np.float64)
        p /= p.sum()
        next_id = 1000
        for flow in sc.traffic.flows:
            for lane_id in flow.lanes:
                if lane_id not in self.layout.lanes:
                    raise ConfigError(f"traffic.flows: unknown lane {lane_id!r}; valid: "
                                      f"{sorted(self.layout.lanes)}")
                if flow.rate_vph <= 0:
                    continue
                t = float(rng.exponential(3600.0 / flow.rate_vph)) * 0.5
                routes = self.layout.routes_from(lane_id)
                while t < sc.duration:
                    cls = str(rng.choice(classes, p=p))
                    v = float(rng.uniform(*flow.speed))
                    route = _pick_route(routes, self.layout, flow.turning, rng)
                    agents.append(self._vehicle_agent(next_id, cls, route, t, 0.0, v, v, rng))
                    next_id += 1
                    # Arrivals: shifted exponential headways (≥ 1.2 s), as on real roads.
                    t += 1.2 + float(rng.exponential(max(3600.0 / flow.rate_vph - 1.2, 0.1)))
        for vs in sc.vehicles:
            for lid in vs.route:
                if lid not in self.layout.lanes:
                    raise ConfigError(f"vehicles[{vs.id}].route: unknown lane {lid!r}")
            a = self._vehicle_agent(vs.id, vs.cls, list(vs.route), vs.t, vs.s, vs.speed,
                                    vs.desired_speed or vs.speed, rng, paint=vs.paint)
            a.reaction = vs.reaction
            a.headway = vs.headway
            a.scripted = vs.scripted
            a.ignore_signals = vs.ignore_signals
            a.ignore_pedestrians = vs.ignore_pedestrians
            a.events = [Event(e.kind, e.t, e.value, e.duration, e.to) for e in vs.events]
            agents.append(a)
        for ps in sc.pedestrians:
            agents.append(self._pedestrian_agent(ps.id, ps.crosswalk, ps.t, ps.speed, ps.reverse,
                                                 rng))
        pid = 5000
        for pf in sc.traffic.pedestrian_flows:
            for ci in pf.crosswalks:
                if pf.rate_ph <= 0:
                    continue
                t = float(rng.exponential(3600.0 / pf.rate_ph))
                while t < sc.duration:
                    agents.append(self._pedestrian_agent(pid, ci, t, float(rng.uniform(1.1, 1.6)),
                                                         bool(rng.uniform() < 0.5), rng))
                    pid += 1
                    t += float(rng.exponential(3600.0 / pf.rate_ph))
        return agents

    def _vehicle_agent(self, aid: int, cls: str, route: list[str], t: float, s: float,
                       v: float, v_des: float, rng: np.random.Generator,
                       paint: tuple[float, float, float] | None = None) -> Agent:
        scale = np.clip(rng.normal(1.0, 0.035, 3), 0.92, 1.08)
        shape = SHAPES[cls]
        return Agent(
            id=aid, kind="vehicle", cls=cls, length=shape.length * scale[1],
            width=shape.width * scale[0], height=shape.height * scale[2], route=route,
            t_spawn=t, s_init=s, v_init=v, v_des=v_des,
            reaction=float(rng.uniform(0.3, 0.8)), headway=float(rng.uniform(1.0, 1.8)),
            a_max=float(rng.uniform(1.2, 2.2)) if cls not in ("bus", "truck") else 1.0,
            extra={"scale": scale, "paint": paint or random_paint(rng)},
        )

    def _pedestrian_agent(self, aid: int, ci: int, t: float, speed: float, reverse: bool,
                          rng: np.random.Generator) -> Agent:
        cws = self.layout.crosswalks
        if not 0 <= ci < len(cws):
            raise ConfigError(f"pedestrian {aid}: crosswalk {ci} does not exist "
                              f"({len(cws)} in this layout)")
        cw = cws[ci]
        a, b = (cw.b, cw.a) if reverse else (cw.a, cw.b)
        u = (b - a) / np.linalg.norm(b - a)
        n = np.array([-u[1], u[0]])
        lateral = float(rng.uniform(-0.3, 0.3)) * cw.width
        path = LanePath(np.array([a - 1.5 * u, b + 1.5 * u]) + lateral * n)
        height = float(rng.uniform(1.55, 1.9))
        return Agent(id=aid, kind="pedestrian", cls="pedestrian", length=0.3, width=0.5,
                     height=height, path=path, t_spawn=t, v_init=speed, v_des=speed,
                     extra={"shirt": tuple(float(x) for x in rng.uniform(30, 220, 3)),
                            "trousers": tuple(float(x) for x in rng.uniform(20, 120, 3))})

    # --- designed conflicts -------------------------------------------------------------
    def _agent(self, aid: int) -> Agent:
        for a in self.agents:
            if a.id == aid:
                return a
        raise ConfigError(f"design: no road user with id {aid}")

    def _solve_designs(self) -> None:
        for d in self.scenario.design:
            a, b = self._agent(d.a), self._agent(d.b)
            if d.kind == "pet":
                self._solve_pet(a, b, d.target)
            else:
                self._solve_ttc(a, b, d.target)

    def _isolated(self, agents: list[Agent], duration: float) -> dict[int, Track]:
        return TrafficSim(self.layout, agents, duration, self.dt, np.random.default_rng(0),
                          auto_lane_change=False).run()

    def _solve_pet(self, a: Agent, b: Agent, target: float) -> None:
        """Set ``b``'s spawn time so it reaches the crossing ``target`` s after ``a`` left.

        ``a`` must not depend on ``b``: it is simulated with everyone except ``b``. ``b``
        must be scripted (constant speed) on a route that is straight through the crossing.
        """
        if not b.scripted and b.kind == "vehicle":
            raise ConfigError(f"design pet: road user {b.id} must be scripted")
        others = [x for x in self.agents if x.id != b.id]
        tracks = TrafficSim(self.layout, others, self.scenario.duration, self.dt,
                            np.random.default_rng(0), auto_lane_change=False).run()
        ta = tracks[a.id]
        probe = self._isolated([replace(b, t_spawn=0.0)], self.scenario.duration)[b.id]
        res = pet(ta, probe)
        if res is None:
            raise ConfigError(f"design pet: paths of {a.id} and {b.id} do not cross")
        # With b spawned at 0 the PET is measured against a's exit; shift b by the difference.
        _, _, x, _order = res
        from rsu.sim.truth import _occupancy  # the same occupancy the truth uses

        k_a = int(np.argmin(np.linalg.norm(ta.xy - x, axis=1)))
        k_b = int(np.argmin(np.linalg.norm(probe.xy - x, axis=1)))
        oa = _occupancy(ta, x, k_a)
        ob = _occupancy(probe, x, k_b)
        if oa is None or ob is None:
            raise ConfigError(f"design pet: {a.id} and {b.id} never cover the crossing")
        b.t_spawn = max(0.0, oa[1] + target - ob[0])
        # Snap to the step grid so the isolated probe and the full run agree exactly.
        b.t_spawn = round(b.t_spawn / self.dt) * self.dt

    def _solve_ttc(self, a: Agent, b: Agent, target: float) -> None:
        """Bisect the time of ``b``'s (first) lane change so that min TTC(a, b) = target.

        Both must be scripted (their motion does not depend on anyone else).
        """
        ev = next((e for e in b.events if e.kind == "lane_change"), None)
        if ev is None or not (a.scripted and b.scripted):
            raise ConfigError(f"design ttc: {a.id} and {b.id} must be scripted and {b.id} "
                              f"needs a lane_change event")

        def ttc_for(t_lc: float) -> float:
            ev.t = round(t_lc / self.dt) * self.dt
            tr = self._isolated([a, b], self.scenario.duration)
            r = min_ttc(tr[a.id], tr[b.id], self.dt)
            return 0.0 if r is None and _overlapped(tr[a.id], tr[b.id]) else (
                np.inf if r is None else r[0])

        lo, hi = 0.0, self.scenario.duration  # later lane change -> smaller TTC
        for _ in range(30):
            mid = (lo + hi) / 2
            if ttc_for(mid) > target:
                lo = mid
            else:
                hi = mid
            if hi - lo < self.dt / 4:
                break
        # Events happen on the step grid: take the grid time whose TTC is nearest the target.
        k0 = int(np.floor(lo / self.dt))
        cands = [(abs(ttc_for(k * self.dt) - target), k) for k in (k0 - 1, k0, k0 + 1, k0 + 2)]
        ev.t = min(cands)[1] * self.dt

    def _designed_report(self) -> list[dict[str, Any]]:
        out = []
        for d in self.scenario.design:
            got = self.conflict_value(d.kind, d.a, d.b)
            out.append({"kind": d.kind, "ids": [d.a, d.b], "target_s": d.target,
                        "value_s": got})
        return out

    def conflict_value(self, kind: str, a: int, b: int) -> float | None:
        """The true minimum TTC / PET of a pair (None when they have none)."""
        ta, tb = self.tracks.get(a), self.tracks.get(b)
        if ta is None or tb is None:
            return None
        if kind == "ttc":
            r = min_ttc(ta, tb, self.dt)
            return None if r is None else r[0]
        r2 = pet(ta, tb)
        return None if r2 is None else r2[0]

    # --- rendering ----------------------------------------------------------------------
    def frame_times(self, duration: float | None = None, start: float = 0.0) -> NDArray:
        end = min(self.scenario.duration, start + (duration or self.scenario.duration))
        n = int(np.floor((end - start) * self.fps + 1e-9))
        return start + np.arange(n) / self.fps

    def frames(self, duration: float | None = None, start: float = 0.0,
               ) -> Iterator[tuple[float, NDArray[np.uint8], FrameTruth]]:
        """Yield (t s, (H, W, 3) uint8 BGR image, FrameTruth) for each frame."""
        for t in self.frame_times(duration, start):
            img, truth = self.render_at(float(t))
            yield float(t), img, truth

    def camera_at(self, t: float) -> Camera:
        """The camera at time ``t``: the nominal one plus sway (slow rotation jitter)."""
        amp = np.radians(self.scenario.render.sway_deg)
        if amp == 0:
            return self.camera
        from calibration.camera import rotation_from_pose

        tilt, roll, _ = (self.camera.pose().tilt, self.camera.pose().roll, 0.0)
        ph = (self.seed % 97) * 0.37
        dt_ = amp * (0.6 * np.sin(2 * np.pi * 0.31 * t + ph) + 0.4 * np.sin(2 * np.pi * 1.7 * t))
        dr = amp * 0.5 * np.sin(2 * np.pi * 0.23 * t + 2 * ph)
        dy = amp * 0.7 * np.sin(2 * np.pi * 0.41 * t + 3 * ph)
        R = rotation_from_pose(tilt + dt_, roll + dr, dy)
        return self.camera.replace(R=R, T=-R @ self.camera.center)

    def _background(self, cam: Camera) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        if cam is self.camera and self._bg_cache is not None:
            return self._bg_cache
        img, dist = self.ground.render(cam, self.size)
        _draw_skyline(img, dist, self._skyline)
        if cam is self.camera:
            self._bg_cache = (img, dist)
        return img, dist

    def instances_at(self, t: float) -> list[tuple[rd.Instance, Track, int]]:
        """Road users present at ``t``: (instance, track, row)."""
        out = []
        for tr in self.tracks.values():
            k = tr.index_at(t, self.dt)
            if k is None:
                continue
            a = tr.agent
            h = float(tr.heading[k])
            fwd = np.array([np.cos(h), np.sin(h)])
            if a.kind == "vehicle":
                scale = np.asarray(a.extra["scale"])
                shape = SHAPES[a.cls]
                cy = (shape.y_front + shape.y_rear) / 2 * scale[1]
                origin = tr.xy[k] - fwd * cy
                mesh = vehicle_mesh(shape).scaled(scale)
                pal = rd.palette_with_body(a.extra["paint"])  # type: ignore[arg-type]
            else:
                origin = tr.xy[k]
                mesh = pedestrian_mesh().scaled((1.0, 1.0, a.height / 1.72))
                pal = rd.BASE_PALETTE.copy()
                pal[rd.Material.SHIRT] = a.extra["shirt"]
                pal[rd.Material.TROUSERS] = a.extra["trousers"]
            inst = rd.Instance(mesh, rd.pose_matrix(h), np.array([origin[0], origin[1], 0.0]),
                               pal, a.id)
            out.append((inst, tr, k))
        return out

    def render_at(self, t: float, *, keypoints: bool = True
                  ) -> tuple[NDArray[np.uint8], FrameTruth]:
        """Render the frame at time ``t`` (s): image and truth.

        Args:
            keypoints: give the vehicles' true keypoints and their visibility (every
                keypoint is tested against its own body, the depth buffer and the other
                road users: 2-6 ms of a 30-ms intersection frame here); False leaves them
                None (a consumer that scores boxes and positions only). Night scenes
                compute them anyway (the lights glow where they are visible).
        """
        img, truth, _ = self.render_layers(t, keypoints=keypoints)
        return img, truth

    def render_layers(self, t: float, *, keypoints: bool = True
                      ) -> tuple[NDArray[np.uint8], FrameTruth, rd.DepthBuffer]:
        """:meth:`render_at` plus the frame's depth buffer (face ids, owners, materials)."""
        cam = self.camera_at(t)
        w, h = self.size
        bg, dist = self._background(cam)
        present = self.instances_at(t)
        insts = [p[0] for p in present]
        mask = rd.shadow_mask(cam, insts, self.lighting, (w, h))
        img = rd.apply_shadow(bg, mask, self.lighting.shadow_strength)
        if self.lighting.night:
            img = rd.night(img, 0.3)
        ids = np.full((h, w), -1, dtype=np.int32)
        depth = rd.rasterize(cam, insts, img, self.lighting, face_ids=ids)
        assert depth is not None
        users = []
        glow_pts, glow_cols, glow_r = [], [], []
        want_kp = keypoints or self.lighting.night
        # GPS positions and bearings of all road users in one pyproj call each
        xy_all = np.array([tr.xy[k] for _, tr, k in present], np.float64).reshape(-1, 2)
        head_all = np.array([float(tr.heading[k]) for _, tr, k in present])
        latlon_all = self.geo.to_latlon(xy_all) if len(present) else np.zeros((0, 2))
        bearing_all = np.atleast_1d(self.geo.heading_to_bearing(head_all)) \
            if len(present) else np.zeros(0)
        for n, (inst, tr, k) in enumerate(present):
            u = self._user_truth(cam, inst, tr, k, depth, want_kp,
                                 latlon_all[n, :2], float(bearing_all[n]))
            users.append(u)
            if self.lighting.night and u.keypoints is not None and u.visibility is not None:
                span = np.linalg.norm(u.keypoints[4] - u.keypoints[5])
                for j in range(4, 8):
                    if u.visibility[j] == 2:
                        glow_pts.append(u.keypoints[j])
                        glow_cols.append((170, 200, 230) if j < 6 else (20, 20, 150))
                        glow_r.append(max(1.5, 0.15 * (span if np.isfinite(span) else 10)))
        if glow_pts:
            img = rd.glow(img, np.asarray(glow_pts), np.asarray(glow_cols), np.asarray(glow_r))
        img = self._nuisance(img, dist, depth, t)
        frame = round(t * self.fps)
        return img, FrameTruth(frame, t, cam, users, self.start_epoch + t), depth

    def _user_truth(self, cam: Camera, inst: rd.Instance, tr: Track, k: int,
                    depth: rd.DepthBuffer, keypoints: bool, latlon: NDArray[np.float64],
                    bearing: float) -> RoadUserTruth:
        a = tr.agent
        w, h = self.size
        uv_all = cam.project(inst.world_vertices())
        box = None
        if np.all(np.isfinite(uv_all)):
            x1, y1 = uv_all.min(axis=0)
            x2, y2 = uv_all.max(axis=0)
            cx1, cy1, cx2, cy2 = max(x1, 0), max(y1, 0), min(x2, w), min(y2, h)
            if cx2 > cx1 and cy2 > cy1:
                box = np.array([cx1, cy1, cx2, cy2])
        kps = vis = None
        if a.kind == "vehicle" and keypoints:
            kps, vis = keypoint_visibility(cam, inst, depth, (w, h))
        xy = tr.xy[k]
        heading = float(tr.heading[k])
        return RoadUserTruth(
            id=a.id, cls=a.cls, box=box, keypoints=kps, visibility=vis, xy=xy.copy(),
            origin_xy=inst.t[:2].copy(), heading=heading, heading_deg=bearing,
            latlon=np.asarray(latlon[:2]), speed=float(tr.speed[k]), accel=float(tr.accel[k]),
            length=a.length, width=a.width, height=a.height,
        )

    def _nuisance(self, img: NDArray[np.uint8], dist: NDArray[np.float32],
                  depth: rd.DepthBuffer, t: float) -> NDArray[np.uint8]:
        r = self.scenario.render
        rng = np.random.default_rng((*self._noise_rng_seed, round(t * self.fps)))
        if r.fog > 0:
            # Road users get one depth per face, which is plenty for fog (it varies over
            # metres, not centimetres).
            d = dist.copy()
            fid = depth.face_id
            if len(depth.face_depth):
                lut = np.append(depth.face_depth, 0.0).astype(np.float32)
                on = fid >= 0
                d[on] = lut[fid[on]]
            veil = (45.0, 40.0, 38.0) if self.lighting.night else (200.0, 200.0, 200.0)
            img = rd.fog(img, d, r.fog, veil)
        if r.rain:
            if self._rain is None:
                rr = np.random.default_rng((*self._noise_rng_seed, 99))
                blank = np.zeros_like(img)
                self._rain = [rd.rain(blank, rr) for _ in range(4)]
            layer = self._rain[int(rng.integers(0, 4))]
            img = cv2.add(cv2.addWeighted(img, 0.9, img, 0.0, 0), layer)
        if r.motion_blur_px > 0:
            img = rd.motion_blur(img, r.motion_blur_px, 0.0)
        if r.noise > 0:
            if self._noise is None:
                self._noise = rd.NoiseBank(img.shape, r.noise, np.random.default_rng(
                    self._noise_rng_seed))
            img = self._noise.apply(img, rng)
        if r.jpeg_quality > 0:
            img = rd.jpeg(img, r.jpeg_quality)
        return img

    # --- output -------------------------------------------------------------------------
    def scenario_truth(self) -> dict[str, Any]:
        """Per-scenario truth: camera, geo reference, conflicts, designed conflicts."""
        return {
            "scenario": self.scenario.name,
            "seed": self.seed,
            "fps": self.fps,
            "duration_s": self.scenario.duration,
            "camera": self.camera.to_dict(),
            "camera_pose": {
                "height_m": self.scenario.camera.height,
                "tilt_deg": self.scenario.camera.tilt_deg,
                "roll_deg": self.scenario.camera.roll_deg,
                "lat": self.scenario.camera.lat,
                "lon": self.scenario.camera.lon,
                "azimuth_deg": self.scenario.camera.azimuth_deg,
            },
            "conflict_model": "oriented footprint rectangles; TTC constant velocity, PET at "
                              "centre-path crossings",
            "conflicts": [c.to_dict() for c in self.conflicts],
            "designed": self.designed,
        }

    def write(self, out: str | Path, duration: float | None = None) -> dict[str, Any]:
        """Write ``out/video.mp4``, ``out/truth.jsonl`` and ``out/scenario.json``."""
        root = Path(out)
        root.mkdir(parents=True, exist_ok=True)
        w, h = self.size
        video = root / "video.mp4"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
        if not writer.isOpened():
            raise ConfigError(f"cannot open a video writer for {video}")
        n = 0
        try:
            with (root / "truth.jsonl").open("w") as fh:
                for _, img, truth in self.frames(duration):
                    writer.write(img)
                    fh.write(json.dumps(truth.to_dict()) + "\n")
                    n += 1
        finally:
            writer.release()
        (root / "scenario.json").write_text(json.dumps(self.scenario_truth(), indent=2))
        return {"frames": n, "video": str(video), "truth": str(root / "truth.jsonl"),
                "scenario_json": str(root / "scenario.json"),
                "conflicts": len(self.conflicts)}


def _overlapped(a: Track, b: Track) -> bool:
    return False


def _pick_route(routes: list[list[str]], layout: Layout, turning: dict[str, float],
                rng: np.random.Generator) -> list[str]:
    if len(routes) == 1:
        return routes[0]
    w = []
    for r in routes:
        mv = next((layout.lanes[x].movement for x in r if layout.lanes[x].movement), "through")
        w.append(turning.get(mv or "through", 0.0))
    p = np.asarray(w, dtype=np.float64)
    if p.sum() <= 0:
        p = np.ones(len(routes))
    return routes[int(rng.choice(len(routes), p=p / p.sum()))]


def _with_reversed_lanes(layout: Layout, scenario: Scenario) -> Layout:
    """Add lanes ``~X`` (lane X driven backwards) that scenario routes mention."""
    wanted = {lid for v in scenario.vehicles for lid in v.route if lid.startswith("~")}
    wanted |= {e.to for v in scenario.vehicles for e in v.events if e.to and e.to.startswith("~")}
    for lid in wanted:
        base = layout.lanes.get(lid[1:])
        if base is None:
            raise ConfigError(f"route lane {lid!r}: no lane {lid[1:]!r} to reverse")
        layout.lanes[lid] = Lane(lid, base.path.reversed(), base.width, base.speed_limit)
    return layout


def _skyline_params(rng: np.random.Generator) -> list[tuple[float, float, float, tuple]]:
    out = []
    x = -0.05
    while x < 1.05:
        w = float(rng.uniform(0.02, 0.12))
        hgt = float(rng.uniform(0.01, 0.08))
        tree = rng.uniform() < 0.6
        col = (tuple(float(c) for c in rng.uniform([30, 60, 30], [70, 110, 70])) if tree else
               tuple(float(c) for c in rng.uniform(90, 170, 3)))
        out.append((x, w, hgt, col))
        x += w * float(rng.uniform(0.6, 1.1))
    return out


def _draw_skyline(img: NDArray[np.uint8], dist: NDArray[np.float32],
                  params: list[tuple[float, float, float, tuple]]) -> None:
    """Trees and buildings standing on the horizon (in place)."""
    h, w = dist.shape
    far = dist >= 1999.0
    cols = far.any(axis=0)
    if not cols.any():
        return
    # Horizon row per column: first ground row below the sky.
    horizon = np.where(cols, far.sum(axis=0), 0)
    for x, bw, bh, col in params:
        x0, x1 = int(x * w), int((x + bw) * w)
        xs = np.clip(np.arange(x0, x1), 0, w - 1)
        if len(xs) == 0:
            continue
        base = int(np.median(horizon[xs]))
        if base <= 0:
            continue
        top = int(base - bh * h)
        cv2.rectangle(img, (x0, top), (x1, base + 2), col, -1)


_KP_COLORS = [(0, 255, 255)] * 4 + [(255, 255, 255)] * 2 + [(0, 0, 255)] * 2 + [(255, 0, 255)] * 4


def draw_truth(image: NDArray[np.uint8], truth: FrameTruth) -> NDArray[np.uint8]:
    """A copy of ``image`` with boxes, ids and keypoints drawn (filled = visible, ring =
    occluded): wheels yellow, headlights white, taillights red, roof corners magenta."""
    out = image.copy()
    for u in truth.users:
        if u.box is None:
            continue
        x1, y1, x2, y2 = (round(v) for v in u.box)
        col = (0, 200, 0) if u.cls != "pedestrian" else (255, 160, 0)
        cv2.rectangle(out, (x1, y1), (x2, y2), col, 1, cv2.LINE_AA)
        cv2.putText(out, f"{u.id} {u.cls} {u.speed * 3.6:.0f}km/h", (x1, max(10, y1 - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
        if u.keypoints is None or u.visibility is None:
            continue
        for j, ((ku, kv), s) in enumerate(zip(u.keypoints, u.visibility, strict=True)):
            if s == 0 or not (np.isfinite(ku) and np.isfinite(kv)):
                continue
            p = (round(ku), round(kv))
            cv2.circle(out, p, 3, _KP_COLORS[j], -1 if s == 2 else 1, cv2.LINE_AA)
    return out
