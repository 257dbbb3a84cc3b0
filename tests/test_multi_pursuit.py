"""Pursuers assigned to tracks: the cost (intercept time, information), the assignment,
hysteresis, the nearest-pursuer baseline."""

import numpy as np
import pytest

from toatrack.model import Estimate
from toatrack.multi.pursuit import CaptureLog, Pursuit, PursuitSettings, _meeting_times
from toatrack.multi.tracks import MultiEstimate, TrackEstimate
from toatrack.navigation import meeting_time
from toatrack.scenario import load_scenario


def _track(tid, y, v=(0.0, 0.0), cov=0.04):
    est = Estimate(epoch=0, position=np.array(y, float), velocity=np.array(v, float),
                   mobiles={}, estimator="map", position_cov=cov * np.eye(2))
    return TrackEstimate(tid, est, 1.0, True, False, 8)


def _pursuit(n_mobiles=2, policy="assign", **kw):
    one = "{start=[0.0, 0.0], max_speed=0.8}"
    sc = load_scenario("multi4", [f"mobiles=[{', '.join([one] * n_mobiles)}]"])
    return Pursuit(sc, policy, PursuitSettings(**kw))


def test_vectorised_meeting_times_are_navigations():
    rng = np.random.default_rng(0)
    rel = rng.normal(0, 10, (6, 5, 2))
    v = rng.normal(0, 0.5, (6, 5, 2))
    speed = rng.uniform(0.3, 1.0, 6)
    tau = _meeting_times(rel, v, speed, 0.5, 60.0)
    for i in range(6):
        for j in range(5):
            ref = meeting_time(rel[i, j], v[i, j], float(speed[i]), 0.5)
            assert tau[i, j] == pytest.approx(60.0 if ref is None else min(ref, 60.0), rel=1e-9)


def test_each_pursuer_takes_the_target_it_reaches_first():
    p = _pursuit()
    z = np.array([[0.0, 0.0], [20.0, 0.0]])
    tracks = [_track(7, [19.0, 1.0]), _track(9, [1.0, 1.0])]
    assert p.assign(z, tracks) == {"mobile/0": 9, "mobile/1": 7}
    # the nearest-pursuer baseline sends both to the target nearest to each
    z2 = np.array([[0.0, 0.0], [8.0, 0.0]])
    nearest = _pursuit(policy="nearest")
    assert nearest.assign(z2, tracks) == {"mobile/0": 9, "mobile/1": 9}
    assert p.assign(z2, tracks) == {"mobile/0": 9, "mobile/1": 7}  # one each


def test_information_term_prefers_the_uncertain_target():
    """Two targets equally far from one pursuer: it takes the one whose covariance its TOA
    reduces most (the uncertain one), and only with the information term on."""
    z = np.array([[0.0, 0.0]])
    tracks = [_track(1, [5.0, 0.0], cov=0.01), _track(2, [-5.0, 0.0], cov=1.0)]
    p = _pursuit(n_mobiles=1)
    c = p.costs(z, tracks)
    assert c[0, 1] < c[0, 0]
    assert p.assign(z, tracks) == {"mobile/0": 2}
    off = _pursuit(n_mobiles=1, info_weight=0.0)
    assert off.costs(z, tracks)[0, 0] == pytest.approx(off.costs(z, tracks)[0, 1])


def test_hysteresis_keeps_a_pair_against_a_small_gain():
    p = _pursuit(hysteresis=2.0, info_weight=0.0)
    z = np.array([[0.0, 0.0], [10.0, 0.0]])
    a = [_track(1, [4.9, 0.0]), _track(2, [5.1, 0.0])]
    p.assignment = {"mobile/0": 2, "mobile/1": 1}  # last epoch's, slightly worse now
    assert p.assign(z, a) == {"mobile/0": 2, "mobile/1": 1}
    p0 = _pursuit(hysteresis=0.0, info_weight=0.0)
    p0.assignment = {"mobile/0": 2, "mobile/1": 1}
    assert p0.assign(z, a) == {"mobile/0": 1, "mobile/1": 2}


def test_more_pursuers_than_targets_all_get_one_and_commands_follow():
    p = _pursuit(n_mobiles=3)
    tracks = [_track(4, [5.0, 5.0], v=(0.1, 0.0)), _track(5, [-5.0, -5.0])]
    est = MultiEstimate(0, tracks, {"mobile/0": np.array([4.0, 4.0]),
                                    "mobile/1": np.array([-4.0, -4.0]),
                                    "mobile/2": np.array([0.0, 0.0])}, {})
    cmds, assignment = p.commands(est)
    assert set(assignment) == {"mobile/0", "mobile/1", "mobile/2"}
    assert assignment["mobile/0"] == 4 and assignment["mobile/1"] == 5
    assert set(cmds) == set(assignment)
    toward = {k: float(np.dot(cmds[k].velocity, tracks[0 if assignment[k] == 4 else 1]
                              .estimate.position - est.mobiles[k])) for k in cmds}
    assert all(v > 0 for v in toward.values())


def test_capture_log_counts_the_last_first_capture():
    log = CaptureLog(0.5)
    log.add(3, {"target/0": np.zeros(2), "target/1": np.ones(2) * 9}, {"mobile/0": np.zeros(2)})
    log.add(7, {"target/0": np.zeros(2), "target/1": np.ones(2) * 9},
            {"mobile/0": np.ones(2) * 9.2})
    assert log.first == {"target/0": 3, "target/1": 7}
    assert log.all_captured(["target/0", "target/1"]) == 7
    assert log.all_captured(["target/0", "target/2"]) is None
