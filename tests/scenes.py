"""Scenes shared by several test files."""

import copy

from toatrack.scenario import load_scenario, parse_scenario


def scenario_3d(overrides=()):
    """example1 lifted to 3-D (anchors at varied heights)."""
    raw = copy.deepcopy(load_scenario("example1").raw)
    raw["dimension"] = 3
    z = [0.0, 6.0, -4.0, 3.0, 8.0, -6.0, 2.0, 5.0, -3.0, 7.0, -8.0, 4.0, -1.0, 9.0, -5.0]
    raw["anchors"]["positions"] = [p + [z[i]] for i, p in enumerate(raw["anchors"]["positions"])]
    raw["target"]["start"] = raw["target"]["start"] + [1.5]
    raw["mobiles"][0]["start"] = raw["mobiles"][0]["start"] + [0.0]
    return parse_scenario(raw).with_overrides(list(overrides))
