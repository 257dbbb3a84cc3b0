"""Targets in the scenario, the world and the measurement layer (keyed draws)."""

import numpy as np
import pytest

from toatrack.measurement import MeasurementModel
from toatrack.multi.measurement import CLUTTER, MultiMeasurement, clutter_window
from toatrack.multi.world import ANONYMOUS, MultiWorld
from toatrack.scenario import ScenarioError, load_scenario
from toatrack.world import World

MULTI = ["mobiles=[]"]


def _epoch(sc, seed, j, world=None):
    world = world or MultiWorld(sc)
    meas = MultiMeasurement.from_scenario(sc, world.tagged(), seed)
    t = world.epoch_time(j)
    em = world.emitters(j)
    te = {e: meas.base.emission_time(j, e, t) for e in em}
    return meas.epoch(j, t, sc.anchor_positions(), em, te, world.emitting(j))


def test_one_target_is_the_single_target_measurement_exactly():
    sc = load_scenario("example3")  # 2 mobiles: phi rows too
    world, single = MultiWorld(sc), World(sc)
    model = MeasurementModel.from_scenario(sc, seed=7)
    for j in (0, 5):
        t = single.epoch_time(j)
        em = single.emitters(j)
        te = {e: model.emission_time(j, e, t) for e in em}
        ref = model.epoch_data(j, t, sc.anchor_positions(), em, te, "target/0")
        got = _epoch(sc, 7, j, world).data
        assert [(s.receiver, s.emitter, s.toa) for s in got.samples] == \
            [(s.receiver, s.emitter, s.toa) for s in ref.samples]


def test_targets_table_schedule_and_tags():
    sc = load_scenario("multi4", MULTI + ["targets.1.period=2.0", "targets.2.first_epoch=3",
                                          "targets.2.last_epoch=5", "targets.0.tagged=true"])
    w = MultiWorld(sc)
    assert w.emitting(0) == ["target/0", "target/1", "target/3"]
    assert w.emitting(1) == ["target/0", "target/3"]
    assert "target/2" in w.emitting(4) and "target/2" not in w.emitting(6)
    assert set(w.target_states(6)) == {"target/0", "target/1", "target/3"}
    ep = _epoch(sc, 0, 0, w)
    labels = {s.emitter for s, o in zip(ep.data.samples, ep.origins, strict=True)
              if o == "target/0"}
    assert labels == {"target/0"}  # tagged: its id; the others anonymous
    assert {s.emitter for s, o in zip(ep.data.samples, ep.origins, strict=True)
            if o == "target/1"} == {ANONYMOUS}


def test_detection_and_clutter_are_keyed_and_as_configured():
    sc = load_scenario("multi4", MULTI + ["multi.detection.probability=0.8",
                                          "multi.detection.false_toas=[2, 3]"])
    lo, hi = clutter_window(sc)
    heard = clutter = total = 0
    for j in range(30):
        a, b = _epoch(sc, 3, j), _epoch(sc, 3, j)
        assert [s.toa for s in a.data.samples] == [s.toa for s in b.data.samples]
        per = {}
        for s, o in zip(a.data.samples, a.origins, strict=True):
            if o == CLUTTER:
                per[s.receiver] = per.get(s.receiver, 0) + 1
                assert lo <= s.toa - a.data.time <= hi and s.emitter == ANONYMOUS
            else:
                heard += 1
        assert all(2 <= n <= 3 for n in per.values()) and len(per) == 8
        clutter += sum(per.values())
        total += 8 * 4
    assert heard / total == pytest.approx(0.8, abs=0.05)  # 960 draws: 4 sigma ~ 0.05
    assert clutter / (30 * 8) == pytest.approx(2.5, abs=0.15)
    # a target's TOA at a receiver does not depend on the other draws
    clean = load_scenario("multi4", MULTI)
    x = {(s.receiver, o): s.toa for s, o in zip(_epoch(sc, 3, 4).data.samples,
                                                _epoch(sc, 3, 4).origins, strict=True)}
    y = {(s.receiver, o): s.toa for s, o in zip(_epoch(clean, 3, 4).data.samples,
                                                _epoch(clean, 3, 4).origins, strict=True)}
    shared = [k for k in x if k in y and k[1] != CLUTTER]
    assert shared and all(x[k] == y[k] for k in shared)


@pytest.mark.parametrize("override, field", [
    (["target={trajectory=\"waypoints\", speed=1.0, waypoints=[[0, 0], [1, 1]]}"],
     "target"),  # both [target] and [[targets]]
    (["targets.0.period=1.5"], "targets[0].period"),
    (["targets.0.first_epoch=5", "targets.0.last_epoch=2"], "targets[0].last_epoch"),
    (["multi.detection.false_toas=[3, 1]"], "multi.detection.false_toas"),
    (["multi.detection.probability=0"], "multi.detection.probability"),
    (["targets.0.path.trajectory=\"spiral\""], "targets[0].path.trajectory"),
])
def test_bad_targets_tables_name_the_field(override, field):
    with pytest.raises(ScenarioError) as e:
        load_scenario("multi4", override)
    assert e.value.field == field


def test_the_single_target_scenarios_see_one_tagged_target():
    sc = load_scenario("example1")
    (t,) = sc.targets
    assert t.tagged and t.path is sc.target and t.period is None
    assert np.array_equal(MultiWorld(sc).emitters(3)["target/0"], World(sc).emitters(3)["target/0"])
