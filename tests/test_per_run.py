"""`per_run` in `simulate --json` (issue 14 item 5): each run's seed, target RMSE, NEES
mean, 2-sigma coverage and capture epoch, so a diverged run is visible without a custom
driver; and the 2-sigma coverage beside `target_nees_mean`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from toatrack.cli import main
from toatrack.scoring import two_sigma_expected


def test_simulate_json_lists_every_run(tmp_path, capsys):
    out = tmp_path / "out.json"
    rc = main(["simulate", "example1", "--estimators", "map", "--runs", "3", "--epochs", "12",
               "--seed", "7", "--workers", "1", "--json", str(out),
               "--set", "estimator.kalman.process_noise=0.01"])
    assert rc == 0
    capsys.readouterr()
    block = json.loads(out.read_text())["estimators"]["map"]
    rows = block["per_run"]
    assert [r["seed"] for r in rows] == [7, 8, 9]
    assert set(rows[0]) == {"seed", "target_rmse_m", "target_nees_mean",
                            "target_nees_within_2sigma", "capture_epoch"}
    # the runs add up to the summary: equal epochs, so the RMSE is the RMS of the runs'
    rms = math.sqrt(np.mean([r["target_rmse_m"] ** 2 for r in rows]))
    assert block["target_rmse_m"] == pytest.approx(rms)
    assert len({r["target_rmse_m"] for r in rows}) == 3  # the runs differ
    for r in rows:
        assert r["target_nees_mean"] > 0 and 0.0 <= r["target_nees_within_2sigma"] <= 1.0
    cover = np.mean([r["target_nees_within_2sigma"] for r in rows])
    assert block["target_nees_within_2sigma"] == pytest.approx(cover)
    assert block["nees_2sigma_expected"] == pytest.approx(1 - math.exp(-2.0))


def test_two_sigma_expected_is_the_chi_square_value():
    assert two_sigma_expected(2) == pytest.approx(0.8647, abs=1e-4)
    assert two_sigma_expected(3) == pytest.approx(0.7385, abs=1e-4)


def test_a_diverged_run_stands_out():
    """A run whose estimates are 42 m off from epoch 3 on (a divergence, staged on the
    trace) shows in per_run under its seed; the good one beside it does not."""
    from toatrack.scenario import load_scenario
    from toatrack.simulator import simulate_run, summarize

    sc = load_scenario("example1", ["epochs=6", "estimator.kalman.process_noise=0.01"])
    good = simulate_run(sc, "kalman", seed=1)
    bad = simulate_run(sc, "kalman", seed=2)
    for e in bad.estimates[3:]:
        e.position = e.position + 30.0
    rows = summarize([good, bad], sc.navigation.capture_radius)["per_run"]
    assert [r["seed"] for r in rows] == [1, 2]
    assert rows[1]["target_rmse_m"] > 10 * rows[0]["target_rmse_m"]
    assert rows[0]["target_nees_mean"] is None  # kalman reports no covariance
