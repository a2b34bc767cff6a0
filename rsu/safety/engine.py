"""The safety stage: road users at one instant in, de-duplicated warnings out.

Per frame :meth:`SafetyEngine.step`:

0. the users are conditioned (:class:`rsu.safety.history.TrackMemory`): a vehicle slower
   than ``heading_hold_speed_mps`` keeps the heading it had while moving and moves along
   it, a user slower than ``rest_speed_mps`` is at rest (the filter's heading and velocity
   of a slow user are noise);
1. a cheap bound drops pairs that cannot touch within the horizon (distance minus the
   circumscribed radii against how far the two can move);
2. exact box TTC (:func:`rsu.safety.ttc.ttc_boxes`) under CV (default) and/or CA with
   stop-at-rest, and for pairs with a contact the time at which it is certain for any
   relative-velocity error up to ``ttc_velocity_margin_mps``;
3. vehicle pairs grade TTC into ``ttc`` warnings with their SSAM conflict type, plus seed
   002's advisory speed for a closing rear-end pair; vehicle–pedestrian pairs grade it into
   ``pedestrian`` warnings (seed 004) — in both cases only where the certain contact falls
   within the horizon; pairs without a TTC warning are checked for a predicted PET at the
   crossing of their paths, reached by both within ``pet_horizon_s`` (``pet``); a pair with
   a user younger than ``min_track_age_s`` raises neither, and a pair's TTC / PET
   condition must hold on ``confirm_frames`` consecutive frames before it is raised
   (:class:`rsu.safety.history.Persistence`);
4. zone rules per vehicle: ``speeding``, ``wrong_way``, ``stopped`` in a live lane;
5. repeats of a still-valid warning are dropped (:class:`rsu.safety.warnings.Deduplicator`).

Pedestrian–pedestrian pairs are never evaluated. ``lat``/``lon`` are filled only when a
geo-converter is given: a callable mapping ground points (M, 2) m to (M, 2) (lat, lon) deg.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from rsu.errors import InputError
from rsu.safety.advisory import advisory_speed, closing_speed, rear_end_roles
from rsu.safety.config import SafetyConfig
from rsu.safety.conflict import REAR_END, conflict_type
from rsu.safety.history import Persistence, TrackMemory
from rsu.safety.pedestrian import pedestrian_pairs, pedestrian_vehicle_pairs
from rsu.safety.pet import predicted_pet
from rsu.safety.rules import RuleParams, ZoneRules
from rsu.safety.state import RoadUsers
from rsu.safety.ttc import circumradius, predict_xy, ttc_boxes
from rsu.safety.warnings import Deduplicator, SafetyWarning, grade
from rsu.safety.zones import Zone, ZoneMap

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
GeoConverter = Callable[[FloatArray], FloatArray]


@dataclass(frozen=True)
class PairAssessment:
    """Surrogate safety measures of the candidate pairs of one frame.

    Attributes:
        i, j: (M,) row indices of the pairs (i < j).
        ttc_s: (M,) s, box TTC (inf: no contact within the horizon, or not evaluated).
        ttc_certain_s: (M,) s, the same with ``ttc_velocity_margin_mps``: first time the
            contact holds for any relative-velocity error up to the margin (inf: none
            within the horizon; equals ``ttc_s`` with a zero margin).
        pet_s: (M,) s, predicted PET (NaN: none).
        conflict: (M,) str, SSAM conflict type from the travel directions.
        contact_xy: (M, 2) m, predicted contact point (TTC) or conflict-area centre (PET),
            NaN where neither exists.
        rel_speed_mps: (M,) m/s, relative speed at the predicted contact (now if none).
        n_pairs: all pairs of the frame (N(N−1)/2); M ≤ n_pairs survive the prefilter.
    """

    i: IntArray
    j: IntArray
    ttc_s: FloatArray
    ttc_certain_s: FloatArray
    pet_s: FloatArray
    conflict: npt.NDArray[np.str_]
    contact_xy: FloatArray
    rel_speed_mps: FloatArray
    n_pairs: int


def candidate_pairs(
    users: RoadUsers,
    horizon_s: float,
    *,
    use_accel: bool = True,
    stop_at_rest: bool = True,
    pet_min_angle_deg: float = 10.0,
) -> tuple[IntArray, IntArray, npt.NDArray[np.bool_]]:
    """Pairs (i < j) that might conflict within the horizon, and which might collide.

    A user moves at most ``reach = |v| H + ½|a| H²`` in H seconds (stopping only shortens
    that). Bounds on the gap between the two circumscribed discs (radius r):

    - PET: both must reach the conflict area — a parallelogram of diameter at most
      ``2 (r_i + r_j) / sin(pet_min_angle)`` — within H, so
      ``gap ≤ reach_i + reach_j + 2 (r_i + r_j) / sin(pet_min_angle)``;
    - TTC: the relative motion moves the offset by at most ``|Δv| H + ½|Δa| H²`` (valid unless
      one of them stops within H, then the sum of reaches is used), so the gap must be below
      that.

    Returns:
        i, j (M,) pairs passing the PET bound; ttc_ok (M,) bool, those also passing the TTC
        bound. Pedestrian–pedestrian pairs are dropped.
    """
    n = len(users)
    i, j = np.triu_indices(n, k=1)
    keep = ~pedestrian_pairs(users, i, j)
    i, j = i[keep], j[keep]
    h = horizon_s
    r = circumradius(users)
    gap = np.hypot(*(users.xy[j] - users.xy[i]).T) - r[i] - r[j]
    acc = np.hypot(users.a[:, 0], users.a[:, 1]) if use_accel else np.zeros(n)
    reach = users.speed * h + 0.5 * acc * h * h
    area = 2.0 * (r[i] + r[j]) / max(math.sin(math.radians(pet_min_angle_deg)), 1e-3)
    loose = gap <= reach[i] + reach[j] + area
    i, j, gap = i[loose], j[loose], gap[loose]
    dv = np.hypot(*(users.v[j] - users.v[i]).T)
    da = np.hypot(*(users.a[j] - users.a[i]).T) if use_accel else np.zeros(i.size)
    tight = gap <= dv * h + 0.5 * da * h * h
    if use_accel and stop_at_rest:
        ts = users.stop_time
        stops = (ts[i] < h) | (ts[j] < h)
        tight |= stops & (gap <= reach[i] + reach[j])
    return i.astype(np.int64), j.astype(np.int64), tight


class SafetyEngine:
    """Pairwise conflicts and zone rules per frame, with de-duplicated warnings.

    Args:
        config: thresholds and models (defaults: :class:`SafetyConfig`()).
        zones: zones to use instead of ``config.zones``.
        geo: optional converter of ground points (M, 2) m to (M, 2) (lat, lon) deg.

    Attributes:
        last: the :class:`PairAssessment` of the latest :meth:`step` (diagnostics, e.g. for
            scoring conflicts against a simulator's truth).
    """

    def __init__(
        self,
        config: SafetyConfig | None = None,
        *,
        zones: ZoneMap | Sequence[Zone] | None = None,
        geo: GeoConverter | None = None,
    ) -> None:
        self.config = config or SafetyConfig()
        if zones is None:
            zones = ZoneMap([z.to_zone() for z in self.config.zones])
        elif not isinstance(zones, ZoneMap):
            zones = ZoneMap(zones)
        self.zones = zones
        self.geo = geo
        c = self.config
        self.rules = ZoneRules(
            zones,
            RuleParams(
                speeding_tolerance_mps=c.speeding_tolerance_kmh / 3.6,
                speeding_critical_ratio=c.speeding_critical_ratio,
                wrong_way_min_rad=math.radians(c.wrong_way_min_deg),
                wrong_way_min_speed_mps=c.wrong_way_min_speed_mps,
                stopped_speed_mps=c.stopped_speed_mps,
                stopped_resume_speed_mps=c.stopped_resume_speed_mps,
                stopped_after_s=c.stopped_after_s,
                max_speed_std_mps=c.max_speed_std_mps,
            ),
        )
        self.dedup = Deduplicator()
        self.memory = TrackMemory(c.heading_hold_speed_mps, c.rest_speed_mps,
                                  max_speed_std_mps=c.max_speed_std_mps)
        self.persistence = Persistence()
        #: candidate pair → frames on which its boxes were seen apart (capped)
        self._apart: dict[tuple[int, int], int] = {}
        self.last: PairAssessment | None = None

    def reset(self) -> None:
        """Forget de-duplication, stopped clocks, track ages, held headings and pending
        confirmations (e.g. after a source restart)."""
        self.dedup.reset()
        self.rules.reset()
        self.memory.reset()
        self.persistence.reset()
        self._apart.clear()
        self.last = None

    def _seen_apart(self, pairs: list[tuple[int, int]], apart_now: npt.NDArray[np.bool_]
                    ) -> IntArray:
        """(M,) frames on which each candidate pair was seen apart, this one included. A
        pair that stops being a candidate (far apart, or a user gone) is forgotten: when it
        comes back it is apart again, and counts from there."""
        cap = self.config.min_apart_frames
        seen = {}
        out = np.empty(len(pairs), np.int64)
        for k, (key, now) in enumerate(zip(pairs, apart_now.tolist(), strict=True)):
            n = min(self._apart.get(key, 0) + int(now), cap)
            seen[key] = out[k] = n
        self._apart = seen
        return out

    # -- measures --------------------------------------------------------------------------

    def assess(self, users: RoadUsers) -> PairAssessment:
        """TTC, PET and conflict type of the candidate pairs (pure: no state touched)."""
        if not isinstance(users, RoadUsers):
            raise InputError(f"SafetyEngine: expected RoadUsers, got {type(users).__name__}")
        c = self.config
        n = len(users)
        use_accel = c.motion_model != "cv"
        i, j, ttc_ok = candidate_pairs(
            users,
            c.horizon_s,
            use_accel=use_accel,
            stop_at_rest=c.stop_at_rest,
            pet_min_angle_deg=c.pet_min_angle_deg,
        )
        m = i.size
        ttc = np.full(m, np.inf)
        certain = np.full(m, np.inf)
        models = {"cv": ("cv",), "ca": ("ca",), "both": ("cv", "ca")}[c.motion_model]
        model_of_ttc = np.full(m, models[0], dtype="<U2")
        pet = np.full(m, np.nan)
        pet_xy = np.full((m, 2), np.nan)
        if m:
            ti, tj = i[ttc_ok], j[ttc_ok]
            sub = np.full(ti.size, np.inf)
            sub_model = np.full(ti.size, models[0], dtype="<U2")
            for model in models:
                t = ttc_boxes(
                    users, ti, tj, model=model, horizon_s=c.horizon_s, stop_at_rest=c.stop_at_rest
                )
                sub_model[t < sub] = model
                sub = np.minimum(sub, t)
            ttc[ttc_ok] = sub
            model_of_ttc[ttc_ok] = sub_model
            certain[ttc_ok] = sub
            if c.ttc_velocity_margin_mps > 0.0:
                # only pairs with a contact can have a certain one
                hit_rows = np.nonzero(ttc_ok)[0][np.isfinite(sub)]
                sure = np.full(hit_rows.size, np.inf)
                for model in models:
                    t = ttc_boxes(
                        users,
                        i[hit_rows],
                        j[hit_rows],
                        model=model,
                        horizon_s=c.horizon_s,
                        stop_at_rest=c.stop_at_rest,
                        velocity_margin_mps=c.ttc_velocity_margin_mps,
                    )
                    sure = np.minimum(sure, t)
                certain[hit_rows] = sure
            for model in models:
                res = predicted_pet(
                    users,
                    i,
                    j,
                    model=model,
                    min_speed_mps=c.moving_speed_mps,
                    min_angle_deg=c.pet_min_angle_deg,
                )
                in_time = res.t_arrive_s <= c.pet_horizon_s
                better = in_time & ~(res.pet_s >= pet)  # NaN-aware: take where pet is NaN
                pet = np.where(better, res.pet_s, pet)
                pet_xy = np.where(better[:, None], res.point, pet_xy)
        travel = users.travel_direction(c.moving_speed_mps)
        conflict = conflict_type(
            travel[i],
            travel[j],
            rear_end_max_deg=c.rear_end_max_deg,
            crossing_min_deg=c.crossing_min_deg,
        )
        # predicted contact point and relative speed there
        contact = pet_xy.copy()
        rel = np.hypot(*(users.v[j] - users.v[i]).T) if m else np.zeros(0)
        hit = np.isfinite(ttc)
        if np.any(hit):
            hi, hj, ht = i[hit], j[hit], ttc[hit]
            xy_i = np.empty((hi.size, 2))
            xy_j = np.empty((hi.size, 2))
            for model in models:
                sel = model_of_ttc[hit] == model
                kw = {"model": model, "stop_at_rest": c.stop_at_rest}
                xy_i[sel] = predict_xy(users, hi[sel], ht[sel], **kw)
                xy_j[sel] = predict_xy(users, hj[sel], ht[sel], **kw)
            contact[hit] = 0.5 * (xy_i + xy_j)
            if use_accel:
                # relative velocity at contact; a user that has stopped by then contributes 0
                ts = users.stop_time if c.stop_at_rest else np.full(n, np.inf)
                ca = model_of_ttc[hit] == "ca"

                def vel(k: IntArray) -> FloatArray:
                    moving = (ht < ts[k])[:, None]
                    return np.where(moving, users.v[k] + users.a[k] * ht[:, None], 0.0)

                rel_ca = np.hypot(*(vel(hj) - vel(hi)).T)
                rel[np.nonzero(hit)[0][ca]] = rel_ca[ca]
        assessment = PairAssessment(
            i=i,
            j=j,
            ttc_s=ttc,
            ttc_certain_s=certain,
            pet_s=pet,
            conflict=conflict,
            contact_xy=contact,
            rel_speed_mps=rel,
            n_pairs=n * (n - 1) // 2,
        )
        return assessment

    # -- warnings --------------------------------------------------------------------------

    def step(self, users: RoadUsers, t: float) -> list[SafetyWarning]:
        """Warnings raised at frame time ``t`` s (new, renewed after expiry, or escalated).

        Stateful: call once per frame, in time order, with the users' track ids stable
        across frames (ages, held headings and confirmations are kept per id).
        """
        if not math.isfinite(t):
            raise InputError(f"SafetyEngine.step: frame time must be finite, got {t}")
        if not isinstance(users, RoadUsers):
            raise InputError(f"SafetyEngine: expected RoadUsers, got {type(users).__name__}")
        c = self.config
        rule_users = users
        users, age = self.memory.update(users, t)
        a = self.assess(users)
        self.last = a
        valid_until = t + c.validity_s
        ids = users.id

        slow_relative = a.rel_speed_mps < c.min_relative_speed_mps
        ped = pedestrian_vehicle_pairs(users, a.i, a.j)
        sev_ttc = np.where(
            ped,
            grade(a.ttc_s, c.pedestrian_ttc_s, c.pedestrian_critical_s),
            grade(a.ttc_s, c.ttc_warning_s, c.ttc_critical_s, c.ttc_info_s),
        )
        sev_ttc[slow_relative] = ""
        # a contact that only the velocities' noise brings about is no contact
        sev_ttc[~np.isfinite(a.ttc_certain_s)] = ""
        if not c.warn_on_overlap:
            # boxes that overlap now: a collision no warning can still prevent or, far more
            # often, two neighbours whose boxes touch through a localisation error
            sev_ttc[a.ttc_s <= 0.0] = ""
        sev_pet = grade(a.pet_s, c.pet_warning_s, c.pet_critical_s)
        # velocities of new tracks have not settled: their pairs predict phantom contacts
        # ... nor has the velocity of a filter that gives it a large σ (just restarted)
        known = users.speed_std <= c.max_speed_std_mps
        settled = ((age[a.i] >= c.min_track_age_s) & (age[a.j] >= c.min_track_age_s)
                   & known[a.i] & known[a.j])
        sev_ttc[~settled] = ""
        sev_pet[~settled] = ""
        # the pair's key across frames: by id, not by row (the rows come in the tracker's
        # order, which changes from frame to frame)
        pair_ids = [(x, y) if x < y else (y, x)
                    for x, y in zip(ids[a.i].tolist(), ids[a.j].tolist(), strict=True)]
        # one road user detected twice (a long truck split in two boxes) is a "pair" whose
        # boxes have overlapped ever since both were seen: it has to be seen apart first
        if c.min_apart_frames > 0:
            apart = self._seen_apart(pair_ids, a.ttc_s > 0.0)
            distinct = apart >= c.min_apart_frames
            sev_ttc[~distinct] = ""
            sev_pet[~distinct] = ""
        # a condition counts once it has held on confirm_frames consecutive frames
        has_ttc, has_pet = np.nonzero(sev_ttc != "")[0], np.nonzero(sev_pet != "")[0]
        keys = [("ttc", pair_ids[k]) for k in has_ttc] + [("pet", pair_ids[k]) for k in has_pet]
        ok = self.persistence.confirmed(keys, c.confirm_frames)
        sev_ttc[has_ttc[~ok[: has_ttc.size]]] = ""
        sev_pet[has_pet[~ok[has_ttc.size :]]] = ""
        sev_pet[sev_ttc != ""] = ""  # a pair warns once: TTC, else PET

        rear = (a.conflict == REAR_END) & (sev_ttc != "") & ~ped
        advice = np.full(a.i.size, np.nan)
        if np.any(rear):
            f, ld = rear_end_roles(users, a.i[rear], a.j[rear])
            closing = closing_speed(users, f, ld) > 0.0
            advice[np.nonzero(rear)[0][closing]] = advisory_speed(users, f, ld)[closing]

        raw: list[dict[str, object]] = []
        where: list[FloatArray] = []
        for k in np.nonzero((sev_ttc != "") | (sev_pet != ""))[0]:
            if sev_ttc[k]:
                kind, sev = ("pedestrian" if ped[k] else "ttc"), str(sev_ttc[k])
            else:
                kind, sev = "pet", str(sev_pet[k])
            raw.append(
                {
                    "kind": kind,
                    "severity": sev,
                    "objects": (int(ids[a.i[k]]), int(ids[a.j[k]])),
                    "ttc_s": float(a.ttc_s[k]) if np.isfinite(a.ttc_s[k]) else None,
                    "pet_s": float(a.pet_s[k]) if np.isfinite(a.pet_s[k]) else None,
                    "conflict": str(a.conflict[k]),
                    "advisory_speed_mps": float(advice[k]) if np.isfinite(advice[k]) else None,
                }
            )
            where.append(a.contact_xy[k])
        for hit in self.rules.step(rule_users, t):
            raw.append(
                {
                    "kind": hit.kind,
                    "severity": hit.severity,
                    "objects": (int(ids[hit.index]),),
                    "zone": hit.zone,
                    "speed_mps": hit.speed_mps,
                }
            )
            where.append(users.xy[hit.index])
        if not raw:
            return []
        xy = np.array(where, dtype=np.float64).reshape(-1, 2)
        latlon = self._geo(xy)
        warnings = []
        for fields, p, g in zip(raw, xy.tolist(), latlon.tolist(), strict=True):
            if math.isfinite(p[0]):
                fields.update(x_m=p[0], y_m=p[1])
            if math.isfinite(g[0]):
                fields.update(lat=g[0], lon=g[1])
            warnings.append(SafetyWarning(valid_until=valid_until, t=t, **fields))  # type: ignore[arg-type]
        out = self.dedup.filter(warnings, t)
        log.debug("t=%.3f: %d warnings (%d before de-duplication)", t, len(out), len(warnings))
        return out

    def _geo(self, xy: FloatArray) -> FloatArray:
        """(M, 2) (lat, lon) deg of ground points (M, 2) m; NaN without a converter."""
        latlon = np.full_like(xy, np.nan)
        finite = np.all(np.isfinite(xy), axis=1)
        if self.geo is not None and np.any(finite):
            ll = np.asarray(self.geo(xy[finite]), dtype=np.float64)
            if ll.shape != (int(finite.sum()), 2):
                raise InputError(
                    f"geo-converter: expected shape ({int(finite.sum())}, 2), got {ll.shape}"
                )
            latlon[finite] = ll
        return latlon
