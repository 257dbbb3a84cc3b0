"""The tracker bank: one target bit for bit, association without ids, birth and death,
labels, bad input; the static-fusion baseline."""

import dataclasses
import math

import numpy as np
import pytest

from toatrack.estimators.registry import resolved
from toatrack.model import EpochData, ToaSample
from toatrack.multi.bank import TrackerBank
from toatrack.multi.measurement import CLUTTER, MultiMeasurement
from toatrack.multi.settings import bank_settings
from toatrack.multi.simulator import score_multi, simulate_multi
from toatrack.multi.world import MultiWorld
from toatrack.scenario import ScenarioError, load_scenario
from toatrack.simulator import simulate_run

FAST = ["mobiles=[]", "estimator.kalman.process_noise=0.0046"]


def _multi(*extra: str, epochs: int = 12):
    return resolved(load_scenario("multi4", [*FAST, f"epochs={epochs}", *extra]), ["map"])


def test_one_target_gives_the_single_target_tracker_bit_for_bit():
    """The closed loop (tracker, navigator, mobile) of example1 through the bank equals the
    single-target simulator's, every estimate and command."""
    sc = resolved(load_scenario("example1", ["epochs=15",
                                             "estimator.kalman.process_noise=0.01"]), ["map"])
    a = simulate_run(sc, "map", seed=5)
    b = simulate_multi(sc, seed=5)
    assert len(b.estimates) == 15
    for ea, mb, ca, cb in zip(a.estimates, b.estimates, a.commands, b.commands, strict=True):
        (tb,) = mb.tracks
        eb = tb.estimate
        assert tb.track == 0 and tb.confirmed
        assert np.array_equal(ea.position, eb.position)
        assert np.array_equal(ea.velocity, eb.velocity)
        assert np.array_equal(ea.position_cov, eb.position_cov)
        assert all(np.array_equal(ea.mobiles[k], eb.mobiles[k]) for k in ea.mobiles)
        assert (ea.status, ea.n_toa, ea.missing) == (eb.status, eb.n_toa, eb.missing)
        assert {k: c.velocity.tolist() for k, c in ca.items()} == \
            {k: c.velocity.tolist() for k, c in cb.items()}


def _origins_right(sc, seed, settings=None, epochs=None):
    """Share of the TOAs the bank associates to a track that come from that track's
    majority origin, over epochs 2 ..; and the trace."""
    world = MultiWorld(sc)
    meas = MultiMeasurement.from_scenario(sc, world.tagged(), seed)
    bank = TrackerBank(sc, settings, seed)
    right = total = 0
    confirmed = []
    for j in range(sc.epochs if epochs is None else epochs):
        t = world.epoch_time(j)
        em = world.emitters(j)
        te = {e: meas.base.emission_time(j, e, t) for e in em}
        ep = meas.epoch(j, t, sc.anchor_positions(), em, te, world.emitting(j))
        est = bank.step(ep.data, {}, None)
        confirmed.append(len(est.confirmed))
        if j < 2:
            continue
        reported = {t.track for t in est.confirmed}
        for tr in bank.tracks:
            if tr.id not in reported:
                continue
            # the samples its estimator saw, back to their origins
            got = [ep.origins[i] for i, s in enumerate(ep.data.samples)
                   if tr.estimate is not None and _in(s, tr, ep.data)]
            if got:
                top = max(set(got), key=got.count)
                right += got.count(top)
                total += len(got)
    return right / max(total, 1), confirmed


def _in(sample, tr, data):
    # the track's filter saw this sample relabelled to its emitter: compare TOA and receiver
    return (sample.receiver, sample.toa) in tr._seen


@pytest.fixture(autouse=True)
def _remember_rows(monkeypatch):
    """Record the (receiver, TOA) pairs each track's estimator is handed."""
    orig = TrackerBank._update

    def update(self, tr, data, picked, mobile_rows, controls, expected):
        tr._seen = {(data.samples[i].receiver, data.samples[i].toa) for i, _ in picked}
        return orig(self, tr, data, picked, mobile_rows, controls, expected)

    monkeypatch.setattr(TrackerBank, "_update", update)


@pytest.mark.parametrize("associator", ["gnn", "jpda"])
def test_association_without_ids_finds_each_emitter_and_its_toas(associator):
    """Four anonymous emitters, Pd 0.95, 1-2 false TOAs per anchor: from epoch 2 on four
    confirmed tracks, and nearly every TOA a track takes is its emitter's. (Births at
    once, birth_scans = 1, as the association is what is judged here; the two-scan birth
    is test_two_scan_birth_needs_a_candidate_where_it_recurs)"""
    sc = _multi()
    shares = []
    for seed in (11, 12, 13, 14):  # four paired seeds: one alone sits on the margin
        share, confirmed = _origins_right(sc, seed, bank_settings(sc, associator=associator,
                                                                  birth_scans=1))
        shares.append(share)
        assert confirmed[2:] == [4] * (sc.epochs - 2), seed
    # measured: mean 0.89 (gnn) / 0.89 (jpda), worst seed 0.85 (seed 11, where a track
    # drifts off its target for a few epochs); the wrong ones are TOAs within the noise of
    # the true one
    assert sum(shares) / len(shares) >= 0.85 and min(shares) >= 0.8, shares


def test_clean_scene_is_tracked_exactly():
    """Nearly noise-free, every TOA heard, none false: four tracks from epoch 1 (two-scan
    birth: candidates at epoch 0, born where they recur) within a few centimetres. (A
    track may still take another emitter's TOA where two TOAs at an anchor coincide
    within the noise: 2 % of them here, harmless by construction.)"""
    sc = _multi("multi.detection.probability=1.0", "multi.detection.false_toas=[0, 0]",
                "noise.multipath_db=40", "noise.sensing_db=40")
    share, confirmed = _origins_right(sc, 2)
    assert share >= 0.95 and confirmed == [0] + [4] * (sc.epochs - 1)
    s = score_multi(simulate_multi(sc, seed=2), sc.multi.gospa_cutoff, 0.5)
    assert s.gospa[1:].max() < 0.5 and s.cardinality_error[1:].sum() == 0
    assert s.missed[0] == 4  # nothing reported before a candidate recurs


def test_birth_and_death():
    """A target that appears at epoch 4 gets a confirmed track within two epochs (two-scan
    birth: a candidate at epoch 4 or 5, born where it recurs the epoch after); one that
    stops emitting after epoch 5 is no longer reported three epochs later (existence
    0.98, 0.70, 0.10 after 1, 2, 3 silent epochs at silence = 0.05); nothing else."""
    sc = _multi("targets.1.first_epoch=4", "targets.3.last_epoch=5", epochs=14)
    tr = simulate_multi(sc, seed=4)
    n = [len(e.confirmed) for e in tr.estimates]
    alive = [len(t) for t in tr.truth]
    assert alive == [3] * 4 + [4] * 2 + [3] * 8
    assert n[1:4] == [3] * 3  # targets 0, 2, 3
    assert n[6] == 4  # target 1 in by epoch 6
    assert n[9:] == [3] * 5  # target 3 out by epoch 9
    s = score_multi(tr, sc.multi.gospa_cutoff, 0.5)
    assert s.false.sum() <= 2 and s.swaps == 0


def test_with_ids_the_tracks_are_the_targets():
    sc = _multi(*[f"targets.{k}.tagged=true" for k in range(4)])
    tr = simulate_multi(sc, seed=1, epochs=6)
    for est in tr.estimates:
        assert sorted(t.track for t in est.confirmed) == [0, 1, 2, 3]
        assert est.counts["births"] == 0 or est.epoch == 0
    # TOAs without an id (the false ones) are dropped when every target is tagged
    assert all(e.counts["birth_tuples"] == 0 for e in tr.estimates)


def test_bad_input_is_dropped_not_raised():
    sc = _multi()
    bank = TrackerBank(sc)
    a = sc.anchor_positions()
    samples = [ToaSample("anchor/0", "target/x", 1.0, a["anchor/0"]),
               ToaSample("anchor/1", "target/*", math.nan, a["anchor/1"]),
               ToaSample("anchor/2", "target/*", 3.0, None),
               ToaSample("mobile/9", "target/*", 3.0, None),
               ToaSample("anchor/3", "target/99999", 2.0, a["anchor/3"])]
    est = bank.step(EpochData(0, 0.0, samples))
    assert est.tracks == [] and est.epoch == 0


def test_settings_table_is_validated():
    with pytest.raises(ScenarioError) as e:
        bank_settings(load_scenario("multi4", ["multi.tracker.gate=-1"]))
    assert e.value.field == "multi.tracker.gate"


def test_static_fusion_baseline_tracks_a_clean_scene_and_counts_its_tuples():
    sc = _multi("multi.detection.false_toas=[0, 1]", epochs=6)
    tr = simulate_multi(sc, "static", seed=3)
    s = score_multi(tr, sc.multi.gospa_cutoff, 0.5)
    assert s.missed[2:].max() == 0  # confirmed after 2 hits in 3 epochs
    assert s.hypotheses.min() > 100  # every partial tuple counted
    bank = simulate_multi(sc, seed=3)
    assert score_multi(bank, 5.0, 0.5).hypotheses.mean() < s.hypotheses.mean() / 5


def test_clutter_label_is_not_an_origin_the_bank_sees():
    sc = _multi()
    w = MultiWorld(sc)
    ep = MultiMeasurement.from_scenario(sc, w.tagged(), 0).epoch(
        0, 0.0, sc.anchor_positions(), w.emitters(0), {e: 0.0 for e in w.emitters(0)},
        w.emitting(0))
    assert CLUTTER in ep.origins
    assert all(s.emitter == "target/*" for s in ep.data.samples)
    assert dataclasses.is_dataclass(ep.data)


def test_births_with_pursuers_listening():
    """The mobiles hear the targets too, but births are drawn from anchor TOAs only: a
    mobile without one of a birth's TOAs is no evidence against it. With the four pursuers
    of multi4, all four anonymous emitters have confirmed tracks from epoch 0 (before, the
    four mobiles counted as four missed detections each birth and two emitters were never
    tracked)."""
    sc = resolved(load_scenario("multi4", ["epochs=4"]), ["map"])
    tr = simulate_multi(sc, seed=0)
    assert [len(e.confirmed) for e in tr.estimates] == [0, 4, 4, 4]
    s = score_multi(tr, sc.multi.gospa_cutoff, sc.navigation.capture_radius)
    assert s.missed[1:].sum() == 0 and s.false.sum() == 0


def test_mixed_tagged_and_anonymous_targets():
    """Targets 0 and 1 carry ids, 2 and 3 do not: the tagged ones are tracked under their
    own ids and take no anonymous TOA, the others get anonymous tracks (ids >= 1000)."""
    sc = _multi("targets.0.tagged=true", "targets.1.tagged=true", epochs=6)
    tr = simulate_multi(sc, seed=3)
    for est in tr.estimates[1:]:
        ids = sorted(t.track for t in est.confirmed)
        assert ids[:2] == [0, 1] and len(ids) == 4 and min(ids[2:]) >= 1000
        for t in est.confirmed:
            assert t.labelled == (t.track < 1000)
    s = score_multi(tr, sc.multi.gospa_cutoff, 0.5)
    assert s.swaps == 0 and s.gospa[1:].max() < 2.0


def test_ids_ignored_gives_the_id_less_tracker():
    """`use_labels = false` on a scene where every target is tagged is the id-less tracker:
    the ids change no TOA (paired draws), so its tracks are, to the bit, those of the same
    scene without ids; and the bank that uses the ids has the four targets under their own
    ids every epoch."""
    tagged = [f"targets.{k}.tagged=true" for k in range(4)]
    sc = _multi(*tagged, epochs=6)
    blind = simulate_multi(sc, seed=11, settings=bank_settings(sc, use_labels=False))
    anon = simulate_multi(_multi(epochs=6), seed=11)
    given = simulate_multi(sc, seed=11)
    for b, a in zip(blind.estimates, anon.estimates, strict=True):
        assert [t.track for t in b.tracks] == [t.track for t in a.tracks]
        assert all(np.array_equal(x.estimate.position, y.estimate.position)
                   for x, y in zip(b.tracks, a.tracks, strict=True))
        assert all(t.track >= 1000 for t in b.tracks)
    for est in given.estimates:
        assert sorted(t.track for t in est.confirmed) == [0, 1, 2, 3]


def _clean_epochs(sc, seed, n):
    world = MultiWorld(sc)
    meas = MultiMeasurement.from_scenario(sc, world.tagged(), seed)
    for j in range(n):
        t = world.epoch_time(j)
        em = world.emitters(j)
        te = {e: meas.base.emission_time(j, e, t) for e in em}
        yield meas.epoch(j, t, sc.anchor_positions(), em, te, world.emitting(j)).data


def test_two_scan_birth_needs_a_candidate_where_it_recurs():
    """birth_scans = 1 starts the four tracks at epoch 0; 2 finds them as candidates at
    epoch 0 and starts them at epoch 1 where they recur; and when the previous epoch's
    candidates were elsewhere (here: moved 10 m away), nothing is born."""
    from toatrack.multi.birth import Candidates

    sc = _multi("multi.detection.probability=1.0", "multi.detection.false_toas=[0, 1]",
                epochs=3)
    once = TrackerBank(sc, bank_settings(sc, birth_scans=1), 2)
    assert [len(once.step(d).confirmed) for d in _clean_epochs(sc, 2, 2)] == [4, 4]
    two = TrackerBank(sc, bank_settings(sc), 2)
    assert [len(two.step(d).confirmed) for d in _clean_epochs(sc, 2, 2)] == [0, 4]
    moved = TrackerBank(sc, bank_settings(sc), 2)
    d0, d1 = list(_clean_epochs(sc, 2, 2))
    assert moved.step(d0).tracks == []
    c = moved._candidates
    assert c is not None and len(c.positions) >= 4
    moved._candidates = Candidates(c.positions + 10.0, c.covs)
    assert moved.step(d1).tracks == []


def test_simulate_cli_routes_a_targets_scenario_to_the_bank(tmp_path, capsys):
    """`toatrack simulate` of a scenario with [[targets]] runs the multi-target study: its
    table and JSON (GOSPA by epoch, swaps), the ids reference beside the id-less bank;
    an unknown tracker name is refused with a message, not a traceback."""
    import json

    from toatrack.cli import main

    out = tmp_path / "multi.json"
    rc = main(["simulate", "multi4", "--estimators", "gnn,ids", "--runs", "1", "--epochs",
               "4", "--seed", "3", "--json", str(out), "--set", "mobiles=[]"])
    assert rc == 0
    assert "GOSPA" in capsys.readouterr().out
    d = json.loads(out.read_text())
    assert d["multi_target"] and d["targets"] == 4 and d["gospa"]["cutoff_m"] == 5.0
    gnn, ids = d["trackers"]["gnn"], d["trackers"]["ids"]
    assert len(gnn["gospa_by_epoch_m"]) == 4
    assert gnn["gospa_by_epoch_m"][0] == pytest.approx(math.sqrt(4 * 12.5))  # two-scan
    assert ids["cardinality_error_mean"] == 0.0 and ids["gospa_mean_m"] < 1.0
    assert main(["simulate", "multi4", "--estimators", "nope", "--runs", "1"]) == 2
    assert "unknown multi-target tracker" in capsys.readouterr().err
