"""Zone rules for single road users: speeding, wrong way, stopped in a live lane.

Only vehicles are checked (pedestrians walk where they like at walking pace). Each user is
judged against the highest-priority zone its centre lies in. Stopping needs memory across
frames, so :class:`ZoneRules` keeps, per track id, when it came to rest; a hysteresis band
(stopped below one speed, moving again only above a higher one) keeps speed noise from
restarting the clock.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rsu.safety.conflict import angle_difference
from rsu.safety.state import RoadUsers
from rsu.safety.zones import ZoneMap


@dataclass(frozen=True)
class RuleHit:
    """One rule violation by road user ``index`` (row in the RoadUsers of that frame)."""

    kind: str  # "speeding" | "wrong_way" | "stopped"
    severity: str
    index: int
    zone: str
    speed_mps: float


@dataclass(frozen=True)
class RuleParams:
    """Thresholds of the zone rules (SI units; see :class:`rsu.safety.config.SafetyConfig`)."""

    speeding_tolerance_mps: float = 5.0 / 3.6
    speeding_critical_ratio: float = 1.3
    wrong_way_min_rad: float = np.radians(120.0)
    wrong_way_min_speed_mps: float = 2.0
    stopped_speed_mps: float = 0.5
    stopped_resume_speed_mps: float = 1.0
    stopped_after_s: float = 10.0
    #: speeding and wrong way need a speed its filter knows (σ at most this, m/s): a
    #: filter just restarted on a jumped fix is metres a second off
    max_speed_std_mps: float = np.inf


class ZoneRules:
    """Applies the zone rules frame by frame (stateful only for the stopped-since clock)."""

    def __init__(self, zones: ZoneMap, params: RuleParams | None = None) -> None:
        self.zones = zones
        self.params = params or RuleParams()
        self._stopped_since: dict[int, float] = {}

    def reset(self) -> None:
        self._stopped_since.clear()

    def step(self, users: RoadUsers, t: float) -> list[RuleHit]:
        """Violations at frame time ``t`` s; updates the stopped clocks."""
        p = self.params
        speed = users.speed
        stopped_now = self._update_stopped(users, speed, t)
        if len(self.zones) == 0 or len(users) == 0:
            return []
        zone_idx = self.zones.assign(users.xy)
        zones = self.zones.zones
        checked = ~users.is_pedestrian & (zone_idx >= 0)
        zi = np.where(checked, zone_idx, 0)
        # per-user rule values of its zone (NaN: no such rule there)
        limit = np.array(
            [np.nan if z.speed_limit_mps is None else z.speed_limit_mps for z in zones]
        )[zi]
        lane_dir = np.array(
            [np.nan if z.direction_rad is None else z.direction_rad for z in zones]
        )[zi]
        live = np.array([z.live_lane for z in zones])[zi]
        travel = np.arctan2(users.v[:, 1], users.v[:, 0])
        known = users.speed_std <= p.max_speed_std_mps
        with np.errstate(invalid="ignore"):
            speeding = checked & known & (speed > limit + p.speeding_tolerance_mps)
            critical = speed >= limit * p.speeding_critical_ratio
            wrong = (
                checked
                & known
                & (speed >= p.wrong_way_min_speed_mps)
                & (angle_difference(travel, lane_dir) >= p.wrong_way_min_rad)
            )
        stopped = checked & live & stopped_now
        hits: list[RuleHit] = []
        for kind, mask in (("speeding", speeding), ("wrong_way", wrong), ("stopped", stopped)):
            for k in np.nonzero(mask)[0]:
                if kind == "speeding":
                    sev = "critical" if critical[k] else "warning"
                else:
                    sev = "critical" if kind == "wrong_way" else "warning"
                hits.append(RuleHit(kind, sev, int(k), zones[zone_idx[k]].name, float(speed[k])))
        return hits

    def _update_stopped(self, users: RoadUsers, speed: np.ndarray, t: float) -> np.ndarray:
        """(N,) bool: stopped for at least ``stopped_after_s``. Forgets ids no longer seen."""
        p = self.params
        ids = users.id.tolist()
        seen = set(ids)
        since = {i: s for i, s in self._stopped_since.items() if i in seen}
        out = np.zeros(len(ids), dtype=bool)
        for k, tid in enumerate(ids):
            if tid in since:
                if speed[k] > p.stopped_resume_speed_mps:
                    del since[tid]
            elif speed[k] < p.stopped_speed_mps:
                since[tid] = t
            out[k] = tid in since and t - since[tid] >= p.stopped_after_s
        self._stopped_since = since
        return out
