"""Warning record, severity grading and de-duplication."""

from __future__ import annotations

import numpy as np
import pytest

from rsu.errors import InputError
from rsu.safety.warnings import Deduplicator, SafetyWarning, grade

CONTRACT = ["kind", "severity", "objects", "ttc_s", "pet_s", "lat", "lon", "valid_until"]


def test_grade_thresholds() -> None:
    x = np.array([0.0, 1.5, 1.51, 3.0, 3.01, 4.9, np.inf, np.nan])
    assert grade(x, 3.0, 1.5).tolist() == [
        "critical",
        "critical",
        "warning",
        "warning",
        "",
        "",
        "",
        "",
    ]
    assert grade(x, 3.0, 1.5, info_at=5.0).tolist()[4:6] == ["info", "info"]
    assert grade(x, 1.5).tolist()[:3] == ["warning", "warning", ""]  # no critical level


def test_to_dict_has_contract_fields_in_order() -> None:
    w = SafetyWarning(
        "ttc", "warning", (5, 3), ttc_s=2.0, valid_until=11.0, x_m=1.0, y_m=2.0, conflict="rear_end"
    )
    d = w.to_dict()
    assert list(d)[: len(CONTRACT)] == CONTRACT
    assert d["objects"] == [5, 3] and d["lat"] is None and d["pet_s"] is None
    assert d["conflict"] == "rear_end" and "zone" not in d  # extras only when set
    assert list(w.to_dict(extras=False)) == CONTRACT
    with pytest.raises(InputError, match="warning kind"):
        SafetyWarning("collision", "warning", (1, 2))
    with pytest.raises(InputError, match="warning severity"):
        SafetyWarning("ttc", "high", (1, 2))


def test_dedup_suppresses_renews_and_escalates() -> None:
    d = Deduplicator()

    def w(t: float, sev: str = "warning", objects: tuple[int, ...] = (1, 2), kind: str = "ttc"):
        return SafetyWarning(kind, sev, objects, ttc_s=2.0, valid_until=t + 1.0, t=t)

    assert len(d.filter([w(0.0)], 0.0)) == 1
    assert d.filter([w(0.5, objects=(2, 1))], 0.5) == []  # same pair, either order
    assert len(d.filter([w(0.6, "critical")], 0.6)) == 1  # escalation goes out at once
    assert d.filter([w(0.7, "warning")], 0.7) == []  # a downgrade waits for expiry
    assert len(d.filter([w(1.6, "warning")], 1.6)) == 1  # the critical lapsed at 1.6
    # other pairs and other kinds are separate keys
    assert len(d.filter([w(1.7, objects=(1, 3)), w(1.7, kind="pet")], 1.7)) == 2
    assert len(d) == 3
    d.filter([], 10.0)
    assert len(d) == 0  # expired entries are dropped
