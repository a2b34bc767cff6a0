"""Safety stage: TTC/PET between road users with extents, pedestrian risk, zone rules.

Entry point :class:`SafetyEngine` (``step(users, t) -> list[SafetyWarning]``) on a
:class:`RoadUsers` snapshot of the ground plane; the building blocks live one concept per
module (state, ttc, pet, conflict, pedestrian, zones, rules, advisory, warnings, config,
engine). Example::

    engine = SafetyEngine(SafetyConfig(zones=[...]), geo=to_lat_lon)  # geo optional
    users = RoadUsers(id=ids, cls=classes, xy=xy_m, v=v_mps, a=a_mps2,
                      heading=heading_rad, length=length_m, width=width_m)
    for w in engine.step(users, t=frame_ts):
        message["warnings"].append(w.to_dict())

``heading`` is counter-clockwise from +x (not the messages' compass heading_deg).
"""

from __future__ import annotations

from rsu.safety.config import SafetyConfig, ZoneConfig
from rsu.safety.engine import PairAssessment, SafetyEngine
from rsu.safety.state import RoadUsers
from rsu.safety.warnings import SafetyWarning
from rsu.safety.zones import Zone, ZoneMap

__all__ = [
    "PairAssessment",
    "RoadUsers",
    "SafetyConfig",
    "SafetyEngine",
    "SafetyWarning",
    "Zone",
    "ZoneConfig",
    "ZoneMap",
]
