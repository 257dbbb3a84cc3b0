"""The backend-neutral description of one SDP solve: estimators/sdp.py builds a `Problem`
(scaled coordinates, weights folded in), a backend (sdp_clarabel, sdp_cvxpy) returns a
`Solution`. The row formulas (14), (19) and the phi row of (24) live here once, so both
backends solve the very same rows."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Block:
    """One emitter's rows for a solve, in scaled coordinates. The unweighted rows and the
    box rows are computed once (an epoch re-solves the same block with new weights)."""

    X: np.ndarray  # (n, m) anchor positions
    r: np.ndarray  # (n,) ranges c (toa - ref)
    w: np.ndarray  # (n,) row weights
    box: tuple[np.ndarray, float] | None  # (centre, half-width) or None
    active: bool = True  # False: rows masked, output ignored (cvxpy backend)
    _rows: tuple | None = field(default=None, init=False, repr=False, compare=False)
    _box: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def unweighted_rows(self) -> tuple[np.ndarray, np.ndarray]:
        if self._rows is None:
            X, r = self.X, self.r
            m = X.shape[1]
            A = np.empty((len(r), m + 3))
            A[:, :m] = 2.0 * X
            A[:, m] = -1.0
            A[:, m + 1] = -2.0 * r
            A[:, m + 2] = 1.0
            self._rows = (A, r * r - np.einsum("ij,ij->i", X, X))
        return self._rows

    def box_rows(self, linear_box: bool) -> tuple[np.ndarray, np.ndarray]:
        out = self._box.get(linear_box)
        if out is None:
            out = self._box[linear_box] = box_rows(self.box, self.X.shape[1], linear_box)
        return out


@dataclass
class Problem:
    """Eq. (20)/(22) (one block) or (24)/(27) (joint: block 0 the target, blocks 1.. the
    mobile sensors, one phi row each, weight 0 masks it); one eps bounds every row."""

    dim: int
    blocks: list[Block]
    joint: bool = False
    phi_r: np.ndarray | None = None  # (len(blocks) - 1,) scaled phi ranges (joint)
    phi_w: np.ndarray | None = None  # (len(blocks) - 1,) phi row weights, 0 = no row
    relaxation: str = "paper"  # joint: "paper" (23) or "psd" (one PSD block)
    linear_box: bool = True
    trust: float = 10.0  # rho, in scaled units
    tiebreak: float = 0.0

    @property
    def n_mob(self) -> int:
        return len(self.blocks) - 1 if self.joint else 0


@dataclass
class Solution:
    ok: bool
    status: str  # cvxpy's names: "optimal", "infeasible", ... or an error text
    positions: list[np.ndarray] = field(default_factory=list)  # per block (m,)
    lifted: list[np.ndarray] = field(default_factory=list)  # per block [y, y_s, t_0, t_s]
    objective: float = float("nan")  # eps (+ tiebreak * sum of the per-block eps_e)
    solver_s: float = 0.0  # inside Clarabel's solve() calls
    n_solver_calls: int = 0  # Clarabel solve() calls (constraint-generation rounds)


def residual_rows(blk: Block) -> tuple[np.ndarray, np.ndarray]:
    """(14) as rows: Lambda = A @ [y, y_s, t_0, t_s] + b, weights folded in; (n, m+3), (n,)."""
    A0, b0 = blk.unweighted_rows()
    w = blk.w
    return A0 * w[:, None], b0 * w


def box_rows(box: tuple[np.ndarray, float] | None, m: int, linear_box: bool
             ) -> tuple[np.ndarray, np.ndarray]:
    """RLT rows (19) on [y, y_s] (+ the linear box a <= y <= b): B @ [y, y_s] + bb >= 0.
    A disabled box reads 1 >= 0 (keeps every problem strictly feasible and one shape).
    Plain floats: m <= 3, so a few list operations beat a dozen tiny numpy calls."""
    n_box = 3 + (2 * m if linear_box else 0)
    if box is None:
        return np.zeros((n_box, m + 1)), np.ones(n_box)
    c, h = box
    a = [float(ci) - h for ci in c]
    bt = [float(ci) + h for ci in c]
    rows = [[-2.0 * x for x in a] + [1.0], [-2.0 * x for x in bt] + [1.0],
            [x + y for x, y in zip(a, bt, strict=True)] + [-1.0]]
    bb = [sum(x * x for x in a), sum(x * x for x in bt),
          -sum(x * y for x, y in zip(a, bt, strict=True))]
    if linear_box:
        for sign, off in ((1.0, a), (-1.0, bt)):
            for i in range(m):
                row = [0.0] * (m + 1)
                row[i] = sign
                rows.append(row)
                bb.append(-sign * off[i])
    return np.array(rows), np.array(bb)
