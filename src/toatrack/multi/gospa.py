"""GOSPA (Rahmathullah, Garcia-Fernandez, Svensson 2017) as Stone Soup computes it, and the
track-continuity counts beside it.

For estimated positions X and true positions Y, cut-off c, p = 2, alpha = 2:

    GOSPA = ( min over assignments of  sum_assigned min(d, c)^p
              + c^p / alpha (|X| + |Y| - 2 #assigned) )^(1/p)

solved by `scipy.optimize.linear_sum_assignment` on min(d, c)^p; a pair at d >= c counts as
one missed and one false (c^p / 2 each), exactly Stone Soup's `GOSPAMetric`. The parts
(`localisation`, `missed`, `false`) are, as there, sums of p-th powers, so
distance^p = localisation + missed + false.

`Continuity` follows, epoch by epoch, which track each truth is assigned to (pairs within
c): a *swap* is a truth that goes from one track straight to another, a *break* one that
goes from a track to none (Stone Soup's switching loss counts the first as 1 and the second
as 1/2).
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class Gospa:
    distance: float
    localisation: float  # sum of d^p over assigned pairs (d < c)
    missed: float  # c^p / alpha per truth left unassigned
    false: float  # c^p / alpha per estimate left unassigned
    pairs: tuple[tuple[int, int], ...]  # (estimate index, truth index), d < c


def gospa(estimates: np.ndarray | Sequence, truths: np.ndarray | Sequence, c: float,
          p: float = 2.0, alpha: float = 2.0) -> Gospa:
    """GOSPA between the rows of `estimates` (n, m) and `truths` (k, m)."""
    if alpha != 2.0:
        raise ValueError("gospa: only alpha = 2 (the assignment form) is implemented")
    X = np.asarray(estimates, dtype=float)
    Y = np.asarray(truths, dtype=float)
    dummy = c ** p / alpha
    if X.size == 0 or Y.size == 0:
        X, Y = X.reshape(-1, 1) if X.size == 0 else X, Y.reshape(-1, 1) if Y.size == 0 else Y
        return Gospa(float((dummy * (len(X) + len(Y))) ** (1.0 / p)), 0.0,
                     dummy * len(Y), dummy * len(X), ())
    d = np.sqrt(((X[:, None, :] - Y[None, :, :]) ** 2).sum(axis=2))
    cost = np.minimum(d, c) ** p
    rows, cols = linear_sum_assignment(cost)
    ok = d[rows, cols] < c
    pairs = tuple((int(i), int(j)) for i, j in zip(rows[ok], cols[ok], strict=True))
    loc = float(cost[rows[ok], cols[ok]].sum())
    missed = dummy * (len(Y) - len(pairs))
    false = dummy * (len(X) - len(pairs))
    return Gospa(float((loc + missed + false) ** (1.0 / p)), loc, missed, false, pairs)


@dataclass
class Continuity:
    """Swaps and breaks of the truth-to-track assignment over a run (module docstring)."""

    swaps: int = 0
    breaks: int = 0
    last: dict[Hashable, Hashable | None] = field(default_factory=dict)

    def add(self, assignment: dict[Hashable, Hashable | None]) -> int:
        """One epoch's truth -> track id (None: unassigned); returns this epoch's swaps."""
        new = 0
        for truth, track in assignment.items():
            before = self.last.get(truth)
            if before is not None and track is not None and track != before:
                new += 1
            elif before is not None and track is None:
                self.breaks += 1
            if track is not None or truth in self.last:
                self.last[truth] = track
        self.swaps += new
        return new
