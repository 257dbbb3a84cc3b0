"""Two runs at once, with different run ids and ports, do not see each other."""

from __future__ import annotations

import json
import threading

import pytest

from .conftest import log_of

pytestmark = pytest.mark.integration


def test_two_runs_at_once_are_isolated(make_runner):
    epochs = 15
    runs = [make_runner(scenario="example1", run_id=f"twin-{i}", speed=5.0, epochs=epochs,
                        estimator="wmma", anchor_args=["--jitter", "none"]) for i in (0, 1)]
    assert runs[0].port != runs[1].port
    done = {}

    def go(r):
        done[r.run_id] = r.start(ready_timeout=90) and r.wait_done()

    threads = [threading.Thread(target=go, args=(r,)) for r in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=180)
    for r in runs:
        r.shutdown()
    for r in runs:
        assert done.get(r.run_id), log_of(r)
        s = json.loads((r.run_dir / "summary.json").read_text())
        # exactly one run's worth of traffic: nothing of the twin leaked in
        assert s["messages"]["truth"]["received"] == epochs * 2
        assert s["messages"]["toa"]["received"] == epochs * 31
        assert s["messages"]["estimate"]["received"] == epochs
        assert sum(m["malformed"] for m in s["messages"].values()) == 0
        assert sorted(r.estimates) == list(range(epochs))
