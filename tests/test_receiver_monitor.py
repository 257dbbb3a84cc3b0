"""map's receiver monitor (issue 15 item 5): a receiver whose every range is persistently
long (an insider, a moved anchor, a bad antenna delay) is flagged and left out, counted
as "receiver-bias"; clean receivers are not."""

from __future__ import annotations

import numpy as np
import pytest

from toatrack.estimators import for_scenario
from toatrack.estimators.map.policies import LinkDetector
from toatrack.scenario import load_scenario
from toatrack.simulator import simulate_run

SEEDS = range(4)
EPOCHS = 40


def detector(on: float = 4.5) -> LinkDetector:
    return LinkDetector(0.2, 3.0, 0.5, False, 0.25, 3, receiver_on=on, window=30)


def feed(d: LinkDetector, mean: float, epochs: int, seed: int = 0) -> int | None:
    """Scores of anchor/3's two links with this mean, the others' zero-mean: the epoch
    anchor/3 is first flagged (None: never)."""
    rng = np.random.default_rng(seed)
    keys = tuple((f"anchor/{i}", e) for i in range(8) for e in ("target/0", "mobile/0"))
    for j in range(epochs):
        z = rng.standard_normal(len(keys))
        z[6:8] += mean
        d.update(keys, z)
        if "anchor/3" in d.biased:
            return j
    return None


def test_the_window_test_flags_a_persistent_bias_and_not_noise():
    assert feed(detector(), 1.0, 40) is not None  # 1 sigma on two links: a 4.5-sigma sum
    assert all(feed(detector(), 0.0, 2000, seed) is None for seed in range(3))
    assert feed(detector(on=0.0), 3.0, 100) is None  # 0 turns it off
    d = detector()
    assert feed(d, 2.0, 40) is not None
    rng = np.random.default_rng(5)
    keys = (("anchor/3", "target/0"), ("anchor/3", "mobile/0"))
    for _ in range(30):  # its bias gone: within a window it is back
        d.update(keys, rng.standard_normal(2))
    assert "anchor/3" not in d.biased


def run(sc, seed: int, offset: float):
    tr = simulate_run(sc, "map", seed=seed, epochs=EPOCHS,
                      range_offsets={"anchor/3": offset} if offset else None)
    first = next((e.epoch for e in tr.estimates if "receiver-bias" in e.rejected), None)
    return first, float(np.sqrt(np.mean(tr.target_sq_err[5:])))


@pytest.mark.slow
def test_an_anchor_two_metres_long_is_flagged_within_20_epochs_and_costs_little():
    # measured (seeds 0-3): flagged at 14, 13, 12, 20; RMSE 0.20-0.34 m, as clean
    sc = load_scenario("example1")
    clean = [run(sc, s, 0.0) for s in SEEDS]
    biased = [run(sc, s, 2.0) for s in SEEDS]
    assert all(first is None for first, _ in clean)
    assert all(first is not None and first <= 20 for first, _ in biased), biased
    rmse = np.sqrt(np.mean([r * r for _, r in biased]))
    rmse0 = np.sqrt(np.mean([r * r for _, r in clean]))
    assert rmse <= 1.2 * rmse0, (rmse, rmse0)


def test_it_is_off_under_the_uwb_model_whose_biases_are_persistent_by_design():
    fixed = ["estimator.map.process_noise=0.01"]  # no Kalman tuning: not what is tested
    uwb = load_scenario("uwb-room-nlos-2d", overrides=fixed)
    assert for_scenario(uwb, "map").links.receiver_on == 0
    assert for_scenario(load_scenario("example1", overrides=fixed), "map").links.receiver_on > 0
