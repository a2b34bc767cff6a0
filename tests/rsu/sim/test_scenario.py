"""Scenario files: every built-in loads; bad input names the field."""

from __future__ import annotations

import pytest

from rsu.errors import ConfigError
from rsu.sim.scenario import builtin_scenarios, load_scenario, parse_scenario


def test_builtins_cover_the_layouts_and_behaviours():
    names = builtin_scenarios()
    for want in ("highway", "intersection", "curve", "hard_brake", "red_light", "wrong_way",
                 "stopped_vehicle", "pedestrian_turn"):
        assert want in names
    kinds = {load_scenario(n).layout.kind for n in names}
    assert kinds == {"straight", "curve", "intersection"}


def test_unknown_key_is_named():
    with pytest.raises(ConfigError, match=r"camera\.heigth"):
        parse_scenario({"name": "x", "layout": {"kind": "straight"}, "camera": {"heigth": 3}})


def test_unknown_scenario_lists_builtins():
    with pytest.raises(ConfigError, match="highway"):
        load_scenario("no_such_scenario")


def test_unknown_class_is_named():
    doc = {"name": "x", "layout": {"kind": "straight"},
           "vehicles": [{"id": 1, "class": "tank", "route": ["N1"]}]}
    with pytest.raises(ConfigError, match="tank"):
        parse_scenario(doc)


def test_scenario_file_path(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("name: mine\nduration: 5\nlayout: {kind: curve}\n")
    sc = load_scenario(p)
    assert sc.name == "mine" and sc.layout.kind == "curve"
