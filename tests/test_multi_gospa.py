"""GOSPA (p = 2, alpha = 2) against hand-computed cases, and the continuity counts."""

import math

import numpy as np
import pytest

from toatrack.multi.gospa import Continuity, gospa

C = 5.0  # cut-off; c^p / alpha = 12.5


@pytest.mark.parametrize("X, Y, expected, loc, missed, false", [
    # one pair at 3 m: 3^2
    ([[0, 0]], [[0, 3]], 3.0, 9.0, 0.0, 0.0),
    # a pair at exactly c is no pair: one missed + one false, 12.5 each
    ([[0, 0]], [[3, 4]], 5.0, 0.0, 12.5, 12.5),
    # beyond c: the same
    ([[0, 0]], [[0, 6]], 5.0, 0.0, 12.5, 12.5),
    # one pair at 1 m and a false track: 1 + 12.5
    ([[0, 0], [10, 0]], [[1, 0]], math.sqrt(13.5), 1.0, 0.0, 12.5),
    # no estimates: two missed targets
    (np.zeros((0, 2)), [[0, 0], [1, 1]], 5.0, 0.0, 25.0, 0.0),
    # no targets: one false track
    ([[2, 2]], np.zeros((0, 2)), math.sqrt(12.5), 0.0, 0.0, 12.5),
    # nothing at all
    (np.zeros((0, 2)), np.zeros((0, 2)), 0.0, 0.0, 0.0, 0.0),
    # the optimal assignment, not the greedy one: greedy pairs (2,0)-(1,0) first and pays
    # 1 + 3.5^2 = 13.25; optimal (0,0)-(1,0), (2,0)-(3.5,0) = 1 + 2.25
    ([[0, 0], [2, 0]], [[1, 0], [3.5, 0]], math.sqrt(3.25), 3.25, 0.0, 0.0),
    # 3-D
    ([[0, 0, 0]], [[1, 2, 2]], 3.0, 9.0, 0.0, 0.0),
])
def test_hand_computed_cases(X, Y, expected, loc, missed, false):
    g = gospa(X, Y, C)
    assert g.distance == pytest.approx(expected, abs=1e-12)
    assert g.localisation == pytest.approx(loc, abs=1e-12)
    assert g.missed == pytest.approx(missed)
    assert g.false == pytest.approx(false)
    assert g.distance ** 2 == pytest.approx(g.localisation + g.missed + g.false)


def test_symmetric_and_pairs_name_indices():
    X = [[0, 0], [10, 10], [-7, 1]]
    Y = [[9, 10], [0.5, 0]]
    a, b = gospa(X, Y, C), gospa(Y, X, C)
    assert a.distance == pytest.approx(b.distance)
    assert set(a.pairs) == {(0, 1), (1, 0)}


def test_only_alpha_two():
    with pytest.raises(ValueError):
        gospa([[0, 0]], [[0, 0]], C, alpha=1.0)


def test_continuity_counts_swaps_and_breaks():
    c = Continuity()
    assert c.add({"a": 1, "b": 2}) == 0
    assert c.add({"a": 2, "b": 1}) == 2  # the two tracks exchanged their targets
    c.add({"a": None, "b": 1})  # a lost its track
    assert (c.swaps, c.breaks) == (2, 1)
    c.add({"a": 3, "b": 1})  # a picked up by a new track after a gap: not a swap
    assert (c.swaps, c.breaks) == (2, 1)
    c.add({"a": 3, "b": 1, "c": None})  # a target never tracked is neither
    assert (c.swaps, c.breaks) == (2, 1)
