"""Two runs at once on ONE router, with different run ids: each sees only its own traffic
(the key prefix toatrack/<run> is all that separates them, design.md §2)."""

from __future__ import annotations

import json
import threading
import time

import pytest

from .conftest import log_of

pytestmark = pytest.mark.integration


def test_two_runs_sharing_one_router_are_isolated(make_runner):
    epochs = 15
    first = make_runner(scenario="example1", run_id="twin-0", speed=5.0, epochs=epochs,
                        estimator="wmma", anchor_args=["--jitter", "none"])
    second = make_runner(scenario="example1", run_id="twin-1", speed=5.0, epochs=epochs,
                         estimator="wmma", anchor_args=["--jitter", "none"],
                         port=first.port, own_router=False)
    runs = [first, second]
    assert "router" in first.children and "router" not in second.children
    done = {}
    hold = threading.Event()

    def go(r):
        try:
            done[r.run_id] = r.start(ready_timeout=90) and r.wait_done()
        finally:
            # a child gets PDEATHSIG when the *thread* that started it ends: this one must
            # outlive the run (the first run's router serves the second run too)
            hold.wait(240)

    threads = [threading.Thread(target=go, args=(r,)) for r in runs]
    threads[0].start()
    end = time.time() + 60  # the second run's services connect to the first run's router
    while time.time() < end and "router/0" not in (first.tokens() if first.session else set()):
        time.sleep(0.1)
    threads[1].start()
    end = time.time() + 180
    while time.time() < end and len(done) < 2:
        time.sleep(0.2)
    second.shutdown()  # the router's owner last
    first.shutdown()
    hold.set()
    for t in threads:
        t.join(timeout=30)
    for r in runs:
        assert done.get(r.run_id), log_of(r)
        s = json.loads((r.run_dir / "summary.json").read_text())
        # exactly one run's worth of traffic: nothing of the twin leaked in
        assert s["messages"]["truth"]["received"] == epochs * 2
        assert s["messages"]["toa"]["received"] == epochs * 31
        assert s["messages"]["estimate"]["received"] == epochs
        assert sum(m["malformed"] for m in s["messages"].values()) == 0
        assert sorted(r.estimates) == list(range(epochs))
        assert s["fusion"]["anchors"] == sorted(f"anchor/{i}" for i in range(15))
