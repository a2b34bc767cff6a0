"""Scoring the edge pipeline against the simulator's ground truth.

Used by ``rsu demo``, ``rsu bench pipeline`` and the end-to-end tests. Per frame, tracked
boxes are matched to the true road users' boxes (Hungarian on IoU ≥ 0.3); each track id is
then mapped to the truth id it matched most often. Figures:

* calibration error: f, height (percent), tilt, roll (degrees) of the current camera;
* position RMSE of localised objects within ``max_range_m`` of the camera, with the truth
  expressed in the true camera's scene frame (origin below the camera, y along the optical
  axis) — the frame the pipeline reports in;
* speed MAE of objects whose track is at least ``settle_s`` old, at any range and (second
  figure) within ``max_range_m``;
* identity switches (CLEAR-MOT: a true user matched to a different track than last time);
* class accuracy: the share of matches whose object's class is the user's;
* frames before ``score_from_s`` (scenario time) are left out of all of these (``rsu demo
  --score-after``: the figures once the self-calibration has had that long);
* conflicts: a true conflict (minimum TTC < ``ttc_s``, or PET < ``pet_s``) is a target when
  it was observable: in some scored frame within ``window_s`` of its time both road users
  were in the camera's view (a truth box) and in sight (a vehicle with at least one of
  its keypoints visible: one standing wholly behind a bus or a truck, or a sliver of one
  at the border, is in the frame but not in sight) and — for TTC — their true TTC in that
  frame was below ``ttc_s``. A conflict before the first frame or after the last, with a
  user the camera did not see while it mattered, cannot be warned about by any camera; nor
  can a pedestrian–pedestrian one, which the safety stage by design does not assess (its
  warnings are vehicle–vehicle ``ttc``/``pet`` and vehicle–pedestrian ``pedestrian``).
  Unobservable conflicts are counted apart (``hidden_conflicts``: those of them that
  were in the frame but never in sight while they mattered). A target counts as found
  when a pair warning (ttc, pedestrian or pet: the engine reports a pair once, TTC taking
  precedence) named the same pair within ``window_s`` of its time. Precision: warned pairs whose
  true minimum TTC is below ``ttc_s + margin_s`` (or PET below ``pet_s + margin_s``) over
  all warned pairs (of any kind).

  A warning's track ids are mapped to truth ids with that frame's matches (a track's
  majority vote where it is unmatched in that frame), so an identity switch does not carry
  a warning over to the wrong pair. A warning naming a track that never matched a road
  user, or two tracks of the same road user, is a false warning: it counts as a warned pair
  that is not a true conflict.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from calibration.camera import Camera, _yaw_matrix
from rsu.detections import box_iou
from rsu.pipeline import FrameResult
from rsu.sim.truth import PEDESTRIAN_EXTENT_M, ttc_series

_MIN_IOU = 0.3


def _in_sight(u: Any) -> bool:
    """A road user in the frame that the camera can see: a vehicle with at least one
    keypoint visible (visibility 2), any pedestrian (the simulator gives no keypoints).

    Raises:
        ValueError: a vehicle's truth without keypoint visibility (rendered with
            ``keypoints=False``), which cannot say whether the camera saw it.
    """
    if u.cls == "pedestrian":
        return True
    vis = getattr(u, "visibility", None)
    if vis is None:
        raise ValueError(f"road user {u.id} ({u.cls}) has no keypoint visibility in its "
                         "truth: the conflict scorer needs it (render the truth with "
                         "keypoints: SimSource(truth_keypoints=True))")
    return bool(np.any(np.asarray(vis) == 2))


def _true_ttc(a: Any, b: Any) -> float:
    """True constant-velocity box TTC (s) of two road-user truths now, as
    :func:`rsu.sim.truth.min_ttc` measures it (pedestrians as 0.5 m squares)."""
    def state(u: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
        h = float(u.heading)
        v = float(u.speed) * np.array([[math.cos(h), math.sin(h)]])
        if u.cls == "pedestrian":
            ext = (PEDESTRIAN_EXTENT_M, PEDESTRIAN_EXTENT_M)
        else:
            ext = (float(u.length), float(u.width))
        return np.asarray(u.xy, float).reshape(1, 2), np.array([h]), v, *ext

    return float(ttc_series(*state(a), *state(b))[0])


def scene_xy(true_camera: Camera, world_xy: np.ndarray) -> np.ndarray:
    """(N, 2) world ground points → the true camera's scene frame (DESIGN.md)."""
    pose = true_camera.pose()
    a = _yaw_matrix(pose.yaw)[:2, :2]
    return (np.asarray(world_xy, float) - [pose.x, pose.y]) @ a.T


@dataclass
class Scorer:
    """Accumulates per-frame comparisons; :meth:`summary` gives the figures."""

    true_camera: Camera
    conflicts: list[Any] = field(default_factory=list)
    max_range_m: float = 60.0
    settle_s: float = 1.0
    ttc_s: float = 3.0
    pet_s: float = 1.5
    margin_s: float = 1.0
    window_s: float = 3.0
    #: frames before this scenario time (s) are not scored (the calibration settling)
    score_from_s: float = 0.0
    pos_err: list[float] = field(default_factory=list)
    speed_err: list[float] = field(default_factory=list)
    matches: int = 0
    truth_seen: int = 0
    track_votes: dict[int, Counter] = field(default_factory=lambda: defaultdict(Counter))
    warned: dict[tuple[str, tuple[int, int]], list[float]] = field(
        default_factory=lambda: defaultdict(list)
    )
    #: (kind, (truth id | None, truth id | None)) per warning, with the frame time; the ids
    #: are the frame's matches (None: that track unmatched in that frame).
    warned_frame: list[tuple[str, tuple[int, int], tuple[int | None, int | None], float]] = (
        field(default_factory=list)
    )
    #: conflict keys (kind, sorted ids) seen observable so far (see the module docstring)
    observable: set[tuple[str, tuple[int, int]]] = field(default_factory=set)
    #: conflict keys that were in the frame while they mattered but with a road user hidden
    hidden: set[tuple[str, tuple[int, int]]] = field(default_factory=set)
    pedestrians: set[int] = field(default_factory=set)
    first_seen: dict[int, float] = field(default_factory=dict)
    t0: float | None = None
    #: per speed sample: was the user within ``max_range_m``
    speed_near: list[bool] = field(default_factory=list)
    #: truth id → the track it was last matched to; identity switches counted so far
    last_track: dict[int, int] = field(default_factory=dict)
    id_switches: int = 0
    #: matches whose object carries a class, and those whose class is the user's
    class_matches: int = 0
    class_hits: int = 0

    def add(self, result: FrameResult) -> None:
        truth = result.frame.truth
        if truth is None:
            return
        t_rel = float(truth.t)
        if t_rel < self.score_from_s:
            return
        if self.t0 is None:
            self.t0 = result.frame.ts - t_rel
        users = [u for u in truth.users if u.box is not None]
        self.truth_seen += len(users)
        self.observe(t_rel, users)
        frame_ids: dict[int, int] = {}
        n = len(result.objects.objects)
        if n and users:
            pred_boxes = np.asarray(result.detections.xyxy, float)
            true_boxes = np.array([u.box for u in users], float)
            iou = box_iou(pred_boxes, true_boxes)
            rows, cols = linear_sum_assignment(-iou)
            for r, c in zip(rows, cols, strict=True):
                if iou[r, c] < _MIN_IOU:
                    continue
                self.matches += 1
                obj = result.objects.objects[r]
                u = users[c]
                self.track_votes[obj.id][u.id] += 1
                frame_ids[int(obj.id)] = int(u.id)
                # CLEAR-MOT identity switch: the user is now matched to another track.
                prev = self.last_track.get(int(u.id))
                if prev is not None and prev != int(obj.id):
                    self.id_switches += 1
                self.last_track[int(u.id)] = int(obj.id)
                cls = getattr(obj, "cls", None)
                if cls is not None:
                    self.class_matches += 1
                    self.class_hits += cls == u.cls
                self.first_seen.setdefault(obj.id, t_rel)
                if obj.x_m is None or obj.y_m is None:
                    continue
                txy = scene_xy(self.true_camera, np.asarray(u.xy).reshape(1, 2))[0]
                near = bool(np.hypot(*txy) <= self.max_range_m)
                if near:
                    self.pos_err.append(float(np.hypot(obj.x_m - txy[0], obj.y_m - txy[1])))
                if obj.speed_mps is not None and t_rel - self.first_seen[obj.id] >= self.settle_s:
                    self.speed_err.append(abs(obj.speed_mps - float(u.speed)))
                    self.speed_near.append(near)
        if result.warnings is not None:
            for w in result.warnings.warnings:
                if len(w.objects) == 2:
                    kind = "pet" if w.kind == "pet" else "ttc" if w.kind in (
                        "ttc", "pedestrian") else None
                    if kind:
                        a, b = sorted(int(i) for i in w.objects)
                        self.warned[(kind, (a, b))].append(t_rel)
                        self.warned_frame.append(
                            (kind, (a, b), (frame_ids.get(a), frame_ids.get(b)), t_rel)
                        )

    def _truth_id(self, track_id: int) -> int | None:
        votes = self.track_votes.get(track_id)
        return votes.most_common(1)[0][0] if votes else None

    def observe(self, t: float, users: list[Any]) -> None:
        """Mark the conflicts observable in a frame at scenario time ``t`` s.

        Args:
            users: the road users in view (:class:`rsu.sim.truth.RoadUserTruth`: id, cls,
                xy m, heading rad, speed m/s, length, width m), all in one frame of axes.
        """
        by_id = {int(u.id): u for u in users}
        self.pedestrians.update(k for k, u in by_id.items() if u.cls == "pedestrian")
        for c in self.conflicts:
            a, b = (int(k) for k in c.ids)
            key = (c.kind, (min(a, b), max(a, b)))
            if key in self.observable or abs(float(c.t) - t) > self.window_s:
                continue
            ua, ub = by_id.get(a), by_id.get(b)
            if ua is None or ub is None:
                continue
            if c.kind != "ttc" or _true_ttc(ua, ub) < self.ttc_s:
                if _in_sight(ua) and _in_sight(ub):
                    self.observable.add(key)
                else:
                    self.hidden.add(key)

    def conflict_scores(self) -> dict[str, Any]:
        """Recall over observable true conflicts and precision over warned pairs."""
        truth_min: dict[tuple[str, tuple[int, int]], tuple[float, float]] = {}
        for c in self.conflicts:
            key = (c.kind, tuple(sorted(int(i) for i in c.ids)))
            if key not in truth_min or c.value_s < truth_min[key][0]:
                truth_min[key] = (float(c.value_s), float(c.t))
        # warning times per truth pair; unmappable warnings keyed by their tracks
        warned_truth: dict[tuple[int, int], list[float]] = defaultdict(list)
        false_pairs: set[tuple[int, int]] = set()
        for _kind, tracks, frame_truth, t in self.warned_frame:
            a, b = (f if f is not None else self._truth_id(p)
                    for f, p in zip(frame_truth, tracks, strict=True))
            if a is None or b is None or a == b:
                false_pairs.add(tracks)
                continue
            warned_truth[(min(a, b), max(a, b))].append(t)
        limit = {"ttc": self.ttc_s, "pet": self.pet_s}
        all_targets = [k for k, (v, _) in truth_min.items() if k[0] in limit and v < limit[k[0]]]
        targets = [k for k in all_targets if k in self.observable
                   and not (k[1][0] in self.pedestrians and k[1][1] in self.pedestrians)]
        found = sum(
            1 for key in targets
            if any(abs(t - truth_min[key][1]) <= self.window_s
                   for t in warned_truth.get(key[1], []))
        )
        good = 0
        for pair in warned_truth:
            v_ttc = truth_min.get(("ttc", pair), (math.inf, 0.0))[0]
            v_pet = truth_min.get(("pet", pair), (math.inf, 0.0))[0]
            if v_ttc < self.ttc_s + self.margin_s or v_pet < self.pet_s + self.margin_s:
                good += 1
        n_warned = len(warned_truth) + len(false_pairs)
        return {
            "true_conflicts": len(targets),
            "unobservable_conflicts": len(all_targets) - len(targets),
            "hidden_conflicts": sum(1 for k in all_targets
                                    if k in self.hidden and k not in self.observable),
            "found": found,
            "recall": found / len(targets) if targets else None,
            "warned_pairs": n_warned,
            "unmatched_warned_pairs": len(false_pairs),
            "precision": good / n_warned if n_warned else None,
        }

    def calibration_errors(self, camera: Camera | None) -> dict[str, float | None]:
        if camera is None:
            return {"f_error_pct": None, "height_error_pct": None, "tilt_error_deg": None,
                    "roll_error_deg": None}
        t, e = self.true_camera.pose(), camera.pose()
        return {
            "f_error_pct": 100 * (camera.f - self.true_camera.f) / self.true_camera.f,
            "height_error_pct": 100 * (e.height - t.height) / t.height,
            "tilt_error_deg": math.degrees(e.tilt - t.tilt),
            "roll_error_deg": math.degrees(e.roll - t.roll),
        }

    def summary(self, camera: Camera | None) -> dict[str, Any]:
        pe = np.asarray(self.pos_err)
        se = np.asarray(self.speed_err)
        near = np.asarray(self.speed_near, bool)
        return {
            **self.calibration_errors(camera),
            "position_rmse_m": float(np.sqrt(np.mean(pe**2))) if pe.size else None,
            "position_samples": int(pe.size),
            "speed_mae_kmh": float(np.mean(se) * 3.6) if se.size else None,
            "speed_samples": int(se.size),
            "speed_mae_kmh_within_range": (
                float(np.mean(se[near]) * 3.6) if np.any(near) else None
            ),
            "id_switches": self.id_switches,
            "truth_users_tracked": len(self.last_track),
            "detection_recall": self.matches / self.truth_seen if self.truth_seen else None,
            "class_accuracy": (self.class_hits / self.class_matches
                               if self.class_matches else None),
            "conflicts": self.conflict_scores(),
        }
