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
  precedence) named the same pair within ``window_s`` of its time. A found target's lead
  time (``lead_s`` in the report) is how long before that time, the moment of the smallest
  TTC or of the PET, the first such warning came; negative where it came after (still
  counted as found, but later than a driver needs it). ``found_before_min`` counts the
  found targets with a lead of zero or more; ``median_lead_s`` is the median lead of all
  found targets. Precision: warned pairs whose
  true minimum TTC is below ``ttc_s + margin_s`` (or PET below ``pet_s + margin_s``) over
  all warned pairs (of any kind).

  Each target that was not found gets a cause (``missed_by_cause``): ``untracked`` — a
  road user of the pair was matched to no track while the conflict was observable (from
  the first to the last frame in which it was: the detector missed the user, or it was
  all but hidden); ``one_track`` — one track held both users then (a box on two
  vehicles); ``not_warned`` — both were tracked then but no pair
  warning named any of their tracks together in the window; ``other_identities`` — such a
  warning was raised, but in its frame a track held another road user (an identity switch
  or a box on two vehicles).

  A warning's track ids are mapped to truth ids with that frame's matches (a track's
  majority vote where it is unmatched in that frame), so an identity switch does not carry
  a warning over to the wrong pair. A warning naming a track that never matched a road
  user, or two tracks of the same road user, is a false warning: it counts as a warned pair
  that is not a true conflict.
"""

from __future__ import annotations

import csv
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from calibration.camera import Camera, _yaw_matrix
from rsu.detections import box_iou
from rsu.pipeline import FrameResult
from rsu.sim.truth import PEDESTRIAN_EXTENT_M, ttc_series

_MIN_IOU = 0.3
_TARGET_COLUMNS = ["kind", "user_a", "user_b", "value_s", "t_s", "found", "lead_s", "cause",
                   "tracks_a", "tracks_b"]
_WARNING_COLUMNS = ["t_s", "kind", "track_a", "track_b", "user_a", "user_b", "range_m",
                    "true_min_ttc_s", "true_min_pet_s", "verdict"]
_OBJECT_COLUMNS = ["t_s", "track_id", "user_id", "class", "true_class", "iou", "x_m", "y_m",
                   "true_x_m", "true_y_m", "range_m", "error_m", "pos_std_m", "speed_mps",
                   "true_speed_mps"]
#: A user's matches to one track further apart than this start a new run, s.
_RUN_GAP_S = 0.5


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
    #: per pair warning (:meth:`record_warning`): kind, (track, track), (truth id | None,
    #: truth id | None) — the frame's matches (None: that track unmatched in that frame) —,
    #: the frame time, and the farther of the two objects' reported ranges from the camera,
    #: m (None: one had no position)
    warned_frame: list[tuple[str, tuple[int, int], tuple[int | None, int | None], float,
                             float | None]] = field(default_factory=list)
    #: conflict keys (kind, sorted ids) seen observable so far (see the module docstring)
    observable: set[tuple[str, tuple[int, int]]] = field(default_factory=set)
    #: conflict key → [first, last] scenario times of the frames in which it was observable
    observable_span: dict[tuple[str, tuple[int, int]], list[float]] = field(default_factory=dict)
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
    #: truth id → track id → [first, last] scenario times of its runs of matches (a run
    #: ends at a gap longer than ``_RUN_GAP_S``): which tracks held a user when
    user_runs: dict[int, dict[int, list[list[float]]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(list)))
    #: keep one row per matched object-frame for :meth:`write_report` (off: memory)
    keep_rows: bool = False
    object_rows: list[dict[str, Any]] = field(default_factory=list)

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
                runs = self.user_runs[int(u.id)][int(obj.id)]
                if runs and t_rel - runs[-1][1] <= _RUN_GAP_S:
                    runs[-1][1] = t_rel
                else:
                    runs.append([t_rel, t_rel])
                cls = getattr(obj, "cls", None)
                if cls is not None:
                    self.class_matches += 1
                    self.class_hits += cls == u.cls
                self.first_seen.setdefault(obj.id, t_rel)
                row = self._row(t_rel, obj, u, float(iou[r, c])) if self.keep_rows else None
                if obj.x_m is None or obj.y_m is None:
                    continue
                txy = scene_xy(self.true_camera, np.asarray(u.xy).reshape(1, 2))[0]
                near = bool(np.hypot(*txy) <= self.max_range_m)
                if near:
                    self.pos_err.append(float(np.hypot(obj.x_m - txy[0], obj.y_m - txy[1])))
                if obj.speed_mps is not None and t_rel - self.first_seen[obj.id] >= self.settle_s:
                    self.speed_err.append(abs(obj.speed_mps - float(u.speed)))
                    self.speed_near.append(near)
                if row is not None:
                    row.update(true_x_m=float(txy[0]), true_y_m=float(txy[1]),
                               range_m=float(np.hypot(*txy)),
                               error_m=float(np.hypot(obj.x_m - txy[0], obj.y_m - txy[1])))
        if result.warnings is not None:
            reported = {int(o.id): float(np.hypot(o.x_m, o.y_m))
                        for o in result.objects.objects
                        if o.x_m is not None and o.y_m is not None}
            for w in result.warnings.warnings:
                if len(w.objects) == 2:
                    kind = "pet" if w.kind == "pet" else "ttc" if w.kind in (
                        "ttc", "pedestrian") else None
                    if kind:
                        a, b = sorted(int(i) for i in w.objects)
                        ra, rb = reported.get(a), reported.get(b)
                        self.record_warning(
                            kind, (a, b), (frame_ids.get(a), frame_ids.get(b)), t_rel,
                            max(ra, rb) if ra is not None and rb is not None else None)

    def record_warning(self, kind: str, tracks: tuple[int, int],
                       frame_truth: tuple[int | None, int | None], t: float,
                       range_m: float | None = None) -> None:
        """Count one pair warning (``kind`` "ttc" or "pet") on ``tracks`` (sorted), raised
        at scenario time ``t``; ``frame_truth``: the truth ids the two tracks matched in
        that frame (None: unmatched)."""
        self.warned_frame.append((kind, tracks, frame_truth, t, range_m))

    def _truth_id(self, track_id: int) -> int | None:
        votes = self.track_votes.get(track_id)
        return votes.most_common(1)[0][0] if votes else None

    def _row(self, t: float, obj: Any, u: Any, iou: float) -> dict[str, Any]:
        """One matched object-frame for the report (its position columns are filled in
        by :meth:`add` where the object has a position)."""
        row: dict[str, Any] = {
            "t_s": t, "track_id": int(obj.id), "user_id": int(u.id),
            "class": getattr(obj, "cls", None), "true_class": u.cls, "iou": iou,
            "x_m": obj.x_m, "y_m": obj.y_m, "true_x_m": None, "true_y_m": None,
            "range_m": None, "error_m": None, "pos_std_m": getattr(obj, "pos_std_m", None),
            "speed_mps": obj.speed_mps, "true_speed_mps": float(u.speed),
        }
        self.object_rows.append(row)
        return row

    def _tracks_of(self, user: int, t0: float, t1: float) -> set[int]:
        """Tracks matched to ``user`` at some time within [t0, t1]."""
        return {tid for tid, runs in self.user_runs.get(user, {}).items()
                if any(a <= t1 and b >= t0 for a, b in runs)}

    def _miss_cause(self, key: tuple[str, tuple[int, int]], t: float) -> str:
        """Why the target conflict ``key`` (kind, pair) at ``t`` was not found (module
        docstring)."""
        pair = key[1]
        first, last = self.observable_span.get(key, (t, t))
        during = [self._tracks_of(u, first - _RUN_GAP_S, last + _RUN_GAP_S) for u in pair]
        if not during[0] or not during[1]:
            return "untracked"
        if during[0] & during[1]:
            return "one_track"
        lo, hi = t - self.window_s, t + self.window_s
        held = [self._tracks_of(u, lo, hi) for u in pair]
        for _kind, (a, b), _truth, tw, _range in self.warned_frame:
            if lo <= tw <= hi and ((a in held[0] and b in held[1])
                                   or (a in held[1] and b in held[0])):
                return "other_identities"
        return "not_warned"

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
            if abs(float(c.t) - t) > self.window_s:
                continue
            ua, ub = by_id.get(a), by_id.get(b)
            if ua is None or ub is None:
                continue
            if c.kind != "ttc" or _true_ttc(ua, ub) < self.ttc_s:
                if _in_sight(ua) and _in_sight(ub):
                    self.observable.add(key)
                    span = self.observable_span.setdefault(key, [t, t])
                    span[0], span[1] = min(span[0], t), max(span[1], t)
                else:
                    self.hidden.add(key)

    def _conflict_table(self) -> dict[str, Any]:
        """The per-target and per-warning verdicts behind :meth:`conflict_scores` and the
        report (module docstring)."""
        truth_min: dict[tuple[str, tuple[int, int]], tuple[float, float]] = {}
        for c in self.conflicts:
            key = (c.kind, tuple(sorted(int(i) for i in c.ids)))
            if key not in truth_min or c.value_s < truth_min[key][0]:
                truth_min[key] = (float(c.value_s), float(c.t))

        def true_min(pair: tuple[int, int]) -> tuple[float, float]:
            return (truth_min.get(("ttc", pair), (math.inf, 0.0))[0],
                    truth_min.get(("pet", pair), (math.inf, 0.0))[0])

        # warning times per truth pair; unmappable warnings keyed by their tracks
        warned_truth: dict[tuple[int, int], list[float]] = defaultdict(list)
        false_pairs: set[tuple[int, int]] = set()
        warning_rows = []
        for kind, tracks, frame_truth, t, rng in self.warned_frame:
            a, b = (f if f is not None else self._truth_id(p)
                    for f, p in zip(frame_truth, tracks, strict=True))
            row: dict[str, Any] = {"t_s": t, "kind": kind, "track_a": tracks[0],
                                   "track_b": tracks[1], "user_a": a, "user_b": b,
                                   "range_m": rng, "true_min_ttc_s": None,
                                   "true_min_pet_s": None}
            warning_rows.append(row)
            if a is None or b is None or a == b:
                false_pairs.add(tracks)
                row["verdict"] = "no two road users"
                continue
            pair = (min(a, b), max(a, b))
            warned_truth[pair].append(t)
            v_ttc, v_pet = true_min(pair)
            row.update(true_min_ttc_s=v_ttc if math.isfinite(v_ttc) else None,
                       true_min_pet_s=v_pet if math.isfinite(v_pet) else None,
                       verdict="conflict" if self._is_conflict(v_ttc, v_pet) else "false")
        limit = {"ttc": self.ttc_s, "pet": self.pet_s}
        all_targets = [k for k, (v, _) in truth_min.items() if k[0] in limit and v < limit[k[0]]]
        targets = [k for k in all_targets if k in self.observable
                   and not (k[1][0] in self.pedestrians and k[1][1] in self.pedestrians)]
        target_rows = []
        for key in targets:
            v, t = truth_min[key]
            near = [tw for tw in warned_truth.get(key[1], []) if abs(tw - t) <= self.window_s]
            found = bool(near)
            lo, hi = t - self.window_s, t + self.window_s
            target_rows.append({
                "kind": key[0], "user_a": key[1][0], "user_b": key[1][1], "value_s": v,
                "t_s": t, "found": found, "lead_s": t - min(near) if near else None,
                "cause": "" if found else self._miss_cause(key, t),
                "tracks_a": " ".join(map(str, sorted(self._tracks_of(key[1][0], lo, hi)))),
                "tracks_b": " ".join(map(str, sorted(self._tracks_of(key[1][1], lo, hi)))),
            })
        good = sum(1 for pair in warned_truth if self._is_conflict(*true_min(pair)))
        return {"targets": target_rows, "warnings": warning_rows,
                "n_unobservable": len(all_targets) - len(targets),
                "n_hidden": sum(1 for k in all_targets
                                if k in self.hidden and k not in self.observable),
                "n_warned": len(warned_truth) + len(false_pairs),
                "n_false_pairs": len(false_pairs), "n_good": good}

    def _is_conflict(self, v_ttc: float, v_pet: float) -> bool:
        """A warned pair counts as right: its true minimum TTC or PET near the limits."""
        return v_ttc < self.ttc_s + self.margin_s or v_pet < self.pet_s + self.margin_s

    def conflict_scores(self) -> dict[str, Any]:
        """Recall over observable true conflicts and precision over warned pairs."""
        tab = self._conflict_table()
        targets = tab["targets"]
        found = sum(r["found"] for r in targets)
        causes = Counter({"untracked": 0, "one_track": 0, "not_warned": 0,
                          "other_identities": 0})
        causes.update(r["cause"] for r in targets if not r["found"])
        leads = [r["lead_s"] for r in targets if r["found"]]
        n_warned = tab["n_warned"]
        return {
            "true_conflicts": len(targets),
            "unobservable_conflicts": tab["n_unobservable"],
            "hidden_conflicts": tab["n_hidden"],
            "found": found,
            "recall": found / len(targets) if targets else None,
            "found_before_min": sum(1 for x in leads if x >= 0),
            "median_lead_s": float(np.median(leads)) if leads else None,
            "missed_by_cause": dict(causes),
            "warned_pairs": n_warned,
            "unmatched_warned_pairs": tab["n_false_pairs"],
            "precision": tab["n_good"] / n_warned if n_warned else None,
        }

    def write_report(self, directory: str | Path) -> list[Path]:
        """Write the evidence behind the figures as CSV files in ``directory``:
        ``conflicts.csv`` (each target conflict: found, else why not), ``warnings.csv``
        (each pair warning with the road users it was mapped to and its verdict) and,
        when the scorer kept them (``keep_rows``), ``objects.csv`` (each matched
        object-frame: position and speed against the truth). Returns the paths."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        tab = self._conflict_table()
        tables = {"conflicts.csv": (tab["targets"], _TARGET_COLUMNS),
                  "warnings.csv": (tab["warnings"], _WARNING_COLUMNS)}
        if self.keep_rows:
            tables["objects.csv"] = (self.object_rows, _OBJECT_COLUMNS)
        paths = []
        for name, (rows, columns) in tables.items():
            path = out / name
            with path.open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=columns)
                w.writeheader()
                w.writerows(rows)
            paths.append(path)
        return paths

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
