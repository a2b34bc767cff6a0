"""Safety warnings: the message record, severity grading and de-duplication.

:class:`SafetyWarning` carries the contract fields of a ``warnings`` message entry (DESIGN.md:
kind, severity, objects, ttc_s, pet_s, lat, lon, valid_until) plus optional extras (ground
position, conflict type, zone, advisory speed) that the contract allows as additions.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from rsu.errors import InputError

log = logging.getLogger(__name__)

Kind = Literal["ttc", "pet", "pedestrian", "speeding", "wrong_way", "stopped"]
Severity = Literal["info", "warning", "critical"]
KINDS: tuple[str, ...] = ("ttc", "pet", "pedestrian", "speeding", "wrong_way", "stopped")
SEVERITIES: tuple[str, ...] = ("info", "warning", "critical")
SEVERITY_RANK: dict[str, int] = {s: k for k, s in enumerate(SEVERITIES)}


@dataclass(frozen=True)
class SafetyWarning:
    """One warning.

    Attributes:
        kind: one of :data:`KINDS`.
        severity: one of :data:`SEVERITIES`.
        objects: ids of the road users involved (a pair, or one for zone rules).
        ttc_s: s, time to collision, or None.
        pet_s: s, predicted post-encroachment time, or None.
        lat, lon: degrees, where it happens, or None without a geo-converter.
        valid_until: s (same clock as the frame time), when the warning lapses.
        t: s, frame time it was raised at.
        x_m, y_m: m, where it happens on the ground plane.
        conflict: SSAM conflict type of a pair warning (rear_end, lane_change, crossing).
        zone: name of the zone a rule warning comes from.
        advisory_speed_mps: m/s, for a closing rear-end pair the follower speed that brings
            the closing speed to zero (seed 002).
        speed_mps: m/s, the user's speed for zone-rule warnings.
    """

    kind: str
    severity: str
    objects: tuple[int, ...]
    ttc_s: float | None = None
    pet_s: float | None = None
    lat: float | None = None
    lon: float | None = None
    valid_until: float = 0.0
    t: float = 0.0
    x_m: float | None = None
    y_m: float | None = None
    conflict: str | None = None
    zone: str | None = None
    advisory_speed_mps: float | None = None
    speed_mps: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"warning kind: expected one of {list(KINDS)}, got {self.kind!r}")
        if self.severity not in SEVERITIES:
            raise InputError(
                f"warning severity: expected one of {list(SEVERITIES)}, got {self.severity!r}"
            )
        object.__setattr__(self, "objects", tuple(int(o) for o in self.objects))

    @property
    def key(self) -> tuple[str, tuple[int, ...]]:
        """De-duplication key: the kind and the unordered set of objects."""
        return self.kind, tuple(sorted(self.objects))

    def to_dict(self, extras: bool = True) -> dict[str, Any]:
        """JSON-able dict: the contract fields, then the non-None extras if ``extras``."""
        doc: dict[str, Any] = {
            "kind": self.kind,
            "severity": self.severity,
            "objects": list(self.objects),
            "ttc_s": self.ttc_s,
            "pet_s": self.pet_s,
            "lat": self.lat,
            "lon": self.lon,
            "valid_until": self.valid_until,
        }
        if extras:
            for name in ("x_m", "y_m", "conflict", "zone", "advisory_speed_mps", "speed_mps"):
                value = getattr(self, name)
                if value is not None:
                    doc[name] = value
        return doc


def grade(
    value: npt.ArrayLike,
    warning_at: float,
    critical_at: float | None = None,
    info_at: float | None = None,
) -> npt.NDArray[np.str_]:
    """Severity of time-like values where smaller is worse (TTC, PET).

    Args:
        value: (M,) s; NaN/inf never warn.
        warning_at: s, values ≤ this are "warning".
        critical_at: s, values ≤ this are "critical" (None: never).
        info_at: s, values ≤ this (and above warning_at) are "info" (None: never).

    Returns:
        (M,) str, "" where no warning, else a severity.
    """
    x = np.asarray(value, dtype=np.float64)
    out = np.full(x.shape, "", dtype="<U8")
    finite = np.isfinite(x)
    if info_at is not None:
        out[finite & (x <= info_at)] = "info"
    out[finite & (x <= warning_at)] = "warning"
    if critical_at is not None:
        out[finite & (x <= critical_at)] = "critical"
    return out


class Deduplicator:
    """Suppresses repeats of a warning for the same kind and objects while it is valid.

    A warning passes when no earlier one with its key is still valid at ``t`` (never issued,
    or past its ``valid_until``), or when its severity is higher than the valid one's; it then
    becomes the valid one. So a persisting condition is re-issued once per validity period
    (keeping receivers' copies alive) and an escalation goes out at once.
    """

    def __init__(self) -> None:
        self._active: dict[tuple[str, tuple[int, ...]], SafetyWarning] = {}

    def __len__(self) -> int:
        return len(self._active)

    def reset(self) -> None:
        self._active.clear()

    def filter(self, warnings: list[SafetyWarning], t: float) -> list[SafetyWarning]:
        """The warnings of this frame that are new, renewed or escalated."""
        self._active = {k: w for k, w in self._active.items() if w.valid_until > t}
        out: list[SafetyWarning] = []
        for w in warnings:
            prev = self._active.get(w.key)
            if prev is not None and SEVERITY_RANK[w.severity] <= SEVERITY_RANK[prev.severity]:
                continue
            self._active[w.key] = w
            out.append(w)
        if len(out) < len(warnings):
            log.debug("suppressed %d duplicate warnings at t=%.3f", len(warnings) - len(out), t)
        return out
