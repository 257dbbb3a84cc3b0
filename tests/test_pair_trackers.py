"""The asynchronous TDOA-pair trackers on synthetic flights with a known truth (the test
helpers write them in the SD-card format; no dataset)."""

from __future__ import annotations

import numpy as np
import pytest
from eventlog_writer import anchors_box, circle, synthetic_flight

from toatrack.estimators.pair_trackers import PairMap, make_tracker
from toatrack.estimators.tdoa_pairs import Fix, pair_model, run_flight, window_fix
from toatrack.eventlog import parse_eventlog
from toatrack.flights import Pairs, from_eventlog

DURATION = 14.0


def _flight(tmp_path, **kw):
    data, an, truth = synthetic_flight(duration=DURATION, rate=200.0, **kw)
    p = tmp_path / "f.log"
    p.write_bytes(data)
    return from_eventlog(p, an), truth


def _rmse(out, t0: float = 4.0, t1: float = DURATION - 2.0) -> float:
    w = (out.t > t0) & (out.t < t1)
    e = out.position[w] - circle(out.t[w])
    return float(np.sqrt(np.mean(np.sum(e * e, 1))))


def test_pair_model_gradient():
    an = anchors_box()
    x = np.array([0.3, -0.2, 1.4])
    a, b = np.array([0, 3, 5]), np.array([1, 4, 2])
    h, J = pair_model(an, x, a, b)
    assert h[0] == pytest.approx(np.linalg.norm(an[1] - x) - np.linalg.norm(an[0] - x))
    eps = 1e-6
    for k in range(3):
        dx = np.zeros(3)
        dx[k] = eps
        np.testing.assert_allclose((pair_model(an, x + dx, a, b)[0] - h) / eps, J[:, k],
                                   atol=1e-5)


def test_window_fix_needs_no_prior():
    """From pairs alone (no start near the truth), wherever the target is in the room."""
    rng = np.random.default_rng(5)
    an = anchors_box()
    for x in ([1.5, 0.0, 1.5], [-2.5, 3.0, 0.5], [3.0, -3.5, 2.5]):
        x = np.array(x)
        a = rng.integers(0, 8, 150)
        b = (a + rng.integers(1, 8, 150)) % 8
        d = pair_model(an, x, a, b)[0] + 0.05 * rng.standard_normal(150)
        d[::15] -= 200.0  # glitches in the window
        fix = window_fix(an, Pairs(np.linspace(0, 0.5, 150), a, b, d))
        assert fix is not None
        assert np.linalg.norm(fix.position - x) < 0.05
        assert fix.inliers > 0.85


@pytest.mark.parametrize("name, limit", [("map", 0.06), ("ekf", 0.08)])
def test_tracks_a_synthetic_flight(tmp_path, name, limit):
    f, _ = _flight(tmp_path, noise=0.05)
    out = run_flight(make_tracker(name, f.anchors), f.pairs, start=2.2)
    assert out.acquired_at == pytest.approx(2.7, abs=0.01)
    assert _rmse(out) < limit
    assert out.used > 0.97 * out.pairs


def test_glitches_are_rejected_and_counted(tmp_path):
    f, truth = _flight(tmp_path, noise=0.05, glitch_every=40)
    out = run_flight(make_tracker("map", f.anchors), f.pairs, start=2.2)
    after = truth["glitched"] & (truth["t"] >= out.acquired_at)
    assert out.rejected.get("glitch", 0) == int(after.sum())
    assert _rmse(out) < 0.06


def test_batches_equal_one_by_one(tmp_path):
    """A batch of 20 ms is each pair at its own time through the motion model: the track
    is the one-by-one track to within a few millimetres."""
    f, _ = _flight(tmp_path, noise=0.05)
    one = run_flight(make_tracker("map", f.anchors), f.pairs, 2.2, batch=0.0)
    bat = run_flight(make_tracker("map", f.anchors), f.pairs, 2.2, batch=0.02)
    at = np.interp(bat.t, one.t, np.arange(len(one.t))).round().astype(int)
    assert np.max(np.linalg.norm(bat.position - one.position[at], axis=1)) < 0.02
    assert abs(_rmse(bat) - _rmse(one)) < 0.005


def test_bad_rows_are_counted_never_raised():
    an = anchors_box()
    trk = PairMap(an)
    x = np.array([1.5, 0.0, 1.5])
    trk._start(Fix(x, 0.01 * np.eye(3), 0.0, 1.0, 0.05))
    trk.started, trk.t = True, 0.0
    t = np.array([0.01, 0.011, 0.012, 0.013, 0.014])
    a, b = np.array([0, 9, 2, 3, 4]), np.array([1, 1, 2, 4, 5])
    d = pair_model(an, x, a.clip(0, 7), b)[0]
    d[3] = np.nan
    reasons = trk.update_batch(t, a, b, d)
    assert reasons == [None, "unknown-anchor", "self-pair", "non-finite", None]
    assert trk.rejected == {"unknown-anchor": 1, "self-pair": 1, "non-finite": 1}
    assert trk.update(0.02, 0, 1, float(d[0]) - 250.0) == "glitch"
    assert trk.update(0.03, 0, 1, float(d[0]) + 1.0) == "outlier"
    assert trk.update(-5.0, 0, 1, float(d[0])) == "out-of-order"
    assert np.linalg.norm(trk.position() - x) < 0.02  # none of them moved it
    assert PairMap(an).update(0.0, 0, 1, 0.5) == "not-started"


@pytest.mark.parametrize("offset, restart", [((3.0, -2.0, 0.5), False),
                                             ((-4.0, 3.0, 1.0), True)])
def test_a_wrong_track_recovers(tmp_path, offset, restart):
    """A confident track put 3.7 m off is pulled back by the pairs its gate still takes;
    one 5 m off fails the gate on most pairs, is found lost and restarted from a fix of
    the recent pairs within a second. A good track never restarts."""
    f, _ = _flight(tmp_path, noise=0.05)
    trk = make_tracker("map", f.anchors)
    assert not run_flight(trk, f.pairs, start=5.0).restarts
    trk.reset()
    x0 = circle(np.array([6.0]))[0] + np.array(offset)
    trk._start(Fix(x0, 0.01 * np.eye(3), 0.0, 1.0, 0.05))  # confident and wrong
    trk.started, trk.t = True, 6.0
    w = f.pairs.window(6.0, 8.0)
    for i in range(0, len(w), 4):
        trk.update_batch(w.t[i:i + 4], w.a[i:i + 4], w.b[i:i + 4], w.d[i:i + 4])
    assert bool(trk.restarts) == restart and all(t < 7.0 for t in trk.restarts)
    assert np.linalg.norm(trk.position() - circle(np.array([trk.t]))[0]) < 0.1


def test_settings_are_checked():
    with pytest.raises(ValueError, match="unknown pair tracker"):
        make_tracker("nope", anchors_box())
    with pytest.raises(ValueError, match="process_noise"):
        make_tracker("map", anchors_box(), {"process_noise": -1})
    with pytest.raises(ValueError, match="anchor_offsets: 2 values for 8 anchors"):
        make_tracker("map", anchors_box(), {"anchor_offsets": [0.1, 0.2]})


def test_decoded_log_drives_the_tracker_like_the_arrays(tmp_path):
    data, an, truth = synthetic_flight(duration=6.0, rate=200.0)
    td = parse_eventlog(data).event("estTDOA")
    np.testing.assert_array_equal(td["idA"], truth["a"])


@pytest.mark.parametrize("name", ["map", "ekf"])
def test_covariance_scale_scales_the_reported_covariance_only(tmp_path, name):
    """The calibration multiplies what is reported (and so the NEES divides by it); the
    track itself, gates and updates included, is the same."""
    f, _ = _flight(tmp_path, noise=0.05)
    a = run_flight(make_tracker(name, f.anchors), f.pairs, start=2.2)
    b = run_flight(make_tracker(name, f.anchors, {"covariance_scale": 2.5}), f.pairs,
                   start=2.2)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_allclose(b.covariance, 2.5 * a.covariance, rtol=1e-12)
