"""Restarts into a correct state (issue 7 item 4): fusion and a mobile SIGKILLed mid-run
and restarted by the runner's supervision, with real processes and Zenoh on loopback.

A restarted fusion takes its predecessor's track state, the commands and the missed epochs'
samples from the run's store (the recorder, services/state.py), resumes the estimator
from that state, estimates those epochs in order and gates its statuses until the track
agrees with prior-free fixes; a restarted mobile resumes from its last emission instead
of its start."""

from __future__ import annotations

import math
import os
import signal
import statistics
import threading
import time

import numpy as np
import pytest

from toatrack.estimators import default_name
from toatrack.model import TARGET_ID
from toatrack.simulator import resolve_study, simulate_run

from .conftest import KALMAN_TUNED, log_of

pytestmark = pytest.mark.integration


def kill_when(r, name: str, epoch: int, box: dict) -> threading.Thread:
    """SIGKILL child `name` once the run reaches `epoch` (the runner restarts it)."""

    def go():
        end = time.time() + 120
        while time.time() < end and r.current_epoch() < epoch:
            time.sleep(0.01)
        box["epoch"] = r.current_epoch()
        box["pid"] = r.children[name].proc.pid
        os.killpg(box["pid"], signal.SIGKILL)

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def errors(r, emitter: str, ok_only: bool = True) -> dict[int, float]:
    truth = r.truth.get(emitter, {})
    out = {}
    for j, e in r.estimates.items():
        p = e.position if emitter == TARGET_ID else e.mobiles.get(emitter)
        if p is not None and j in truth and (e.status == "ok" or not ok_only):
            out[j] = math.dist(p, truth[j])
    return out


def test_fusion_killed_resumes_its_track(make_runner):
    """The default tracker in the default (secure) mode: the restarted fusion resumes the
    track state its predecessor published (services/fusion/track.py), estimates the epochs
    it missed from the samples the store kept, and goes on as if nothing had happened: no
    epoch without an estimate, at most 3 degraded after it is back, and its target errors
    after the kill those of the same run without the fault (the offline simulation of the
    same scenario and seed, which the distributed run reproduces sample for sample with
    anchor jitter off): RMSE within 1.2x, no epoch more than 3 sigma (that run's RMS)
    worse than it (issue 15.1). The clean run itself is 3.7x its first 15 epochs' RMS
    off at epoch 78 (0.70 m), so neither those epochs nor its RMS bound one epoch."""
    epochs = 80
    r = make_runner(scenario="example1", run_id="kill-fusion", speed=5.0, epochs=epochs,
                    secure=True, anchor_args=["--jitter", "none"], overrides=KALMAN_TUNED)
    assert r.estimator == default_name()
    assert r.start(), log_of(r)
    box: dict = {}
    killer = kill_when(r, "fusion", 15, box)
    done = r.wait_done()
    status = r.query_fusion()
    killer.join(5)
    r.shutdown()
    assert done, (r.failure, log_of(r))
    k = box["epoch"]
    assert r.children["fusion"].restarts == 1, log_of(r)
    back = next(i["back_at_epoch"] for i in r.incidents if i.get("process") == "fusion"
                and "back_at_epoch" in i)
    missing = [j for j in range(epochs) if j not in r.estimates]
    assert not missing, (missing, log_of(r))
    degraded = [j for j in range(back, epochs) if r.estimates[j].status != "ok"]
    assert len(degraded) <= 3, ({j: r.estimates[j].detail for j in degraded}, log_of(r))
    clean = simulate_run(resolve_study(r.sc, [r.estimator]), r.estimator, r.sc.seed)
    base = {TARGET_ID: clean.truth_target - clean.est_target, **{
        m: clean.truth_mobiles[m] - clean.est_mobile(m) for m in clean.truth_mobiles}}
    for emitter in (TARGET_ID, "mobile/0"):
        err = errors(r, emitter)
        ref = np.linalg.norm(base[emitter], axis=1)
        sigma = math.sqrt(statistics.fmean(ref * ref))
        after = {j: v for j, v in err.items() if j > k}
        assert after, "no ok estimate after the restart"
        rmse = math.sqrt(statistics.fmean(v * v for v in after.values()))
        rmse_clean = math.sqrt(statistics.fmean(ref[j] ** 2 for j in after))
        assert rmse <= 1.2 * rmse_clean, (emitter, rmse, rmse_clean)
        worse = {j: (round(v, 2), round(ref[j], 2)) for j, v in after.items()
                 if v > ref[j] + 3 * sigma}
        assert not worse, (emitter, sigma, worse)
    # it resumed the exported state (not a cold start, not the last estimate), the missed
    # epochs came from the store, and the gate it opened passed
    assert "resuming from the track state of epoch" in log_of(r)
    assert status.get("resumed_from") is not None and status.get("recovered", 0) >= 1
    assert status.get("restart_gate", {}).get("passed_at") is not None, status


def test_mobile_killed_resumes_where_it_stood(make_runner):
    epochs = 50
    r = make_runner(scenario="example1", run_id="kill-mobile", speed=5.0, epochs=epochs,
                    estimator="wmma", anchor_args=["--jitter", "none"])
    assert r.start(), log_of(r)
    box: dict = {}
    killer = kill_when(r, "mobile-0", 12, box)
    r.wait_done()
    killer.join(5)
    r.shutdown()
    assert r.children["mobile-0"].restarts == 1, log_of(r)
    k = box["epoch"]
    truth = r.truth["mobile/0"]
    seen = sorted(truth)
    after = [j for j in seen if j > k]
    assert after, ("the restarted mobile never emitted", log_of(r))
    step = r.sc.mobiles[0].max_speed * r.sc.epoch_interval
    c = r.children["mobile-0"]
    assert c.history == [box["pid"], c.proc.pid] and c.proc.pid != box["pid"]  # for real
    # no jump: consecutive emissions the runner heard are at most one epoch of motion per
    # epoch apart (a gap elsewhere is a message the loaded runner dropped), and across the
    # restart, however many epochs it missed, at most one epoch of motion (it stood still;
    # one more if the runner dropped the first emission after it): a restart from its start
    # would jump ~10 m here. A mobile forked by the zygote is back within 0.2-0.3 s, before
    # its next epoch or the one after (no gap, or one of 2): the no-jump check covers that
    pairs = list(zip(seen, seen[1:], strict=False))
    jumps = {b: math.dist(truth[a], truth[b]) - (b - a) * step for a, b in pairs}
    assert max(jumps.values()) <= 1e-6, {b: round(v, 3) for b, v in jumps.items() if v > 1e-6}
    a, b = max([(a, b) for a, b in pairs if a >= k - 3], key=lambda p: p[1] - p[0])
    if b - a > 2:
        assert math.dist(truth[a], truth[b]) <= step + 1e-6, (a, b)
    # and fusion re-acquired it: no "ok" mobile estimate off by more than 3 sigma or 2 m
    # (measured after a restart: <= 0.66 m; before the re-acquisition, 9-11 m: its
    # dead-reckoned track drifted along commands the dead vehicle never executed)
    err = errors(r, "mobile/0")
    sigma = math.sqrt(statistics.fmean(v * v for j, v in err.items() if j < k))
    bound = max(3 * sigma, 2.0)
    late = {j: round(v, 2) for j, v in err.items() if j >= b and v > bound}
    assert not late, (sigma, late)
    assert [j for j in err if j > b + 5], "no ok estimate after the restart"
    assert "resuming from epoch" in log_of(r)
