"""Direct Clarabel backend of the SDP trackers (the default, `SdpSettings.backend =
"clarabel"`): the problems of `sdp_problem.Problem` written for `clarabel.DefaultSolver`
as SciPy CSC matrices built with numpy, with exact constraint generation for large N.

Standard form: minimise q^T x subject to A x + s = b, s in K. Every constraint below is
written as s = G x + h in K (so A = -G, b = h). Columns x:

* eps (and, with a tiebreak, one eps_e per block, eps_e <= eps);
* per block [y (m), y_s, t_0, t_s]; joint "paper": then one q_k per mobile (23);
  joint "psd": per block [y, t_0, t_s] and the upper triangle of the Gram block S
  (y_s = S_ee, q_k = S_0k) of the one PSD cone [[I, Y], [Y^T, S]] >= 0.

Rows, in cone order: one nonnegative cone (residual rows |Lambda_i| <= eps_e (14), phi
rows, box rows (19), the q bounds (23), trust bounds, eps >= 0), then the second-order
cones |y|^2 <= y_s, t_0^2 <= t_s (16) and, "psd", the PSD triangle cone (upper triangle,
column-major, off-diagonal entries times sqrt 2: Clarabel's convention).

Every problem shape (blocks, row slots per block) has a fixed sparsity pattern, so its
index arrays and CSC permutation are computed once; an epoch writes values only (a row
slot with weight 0 is the harmless row eps >= 0, a disabled box the row 1 >= 0, exactly
the cvxpy backend's masking).

Constraint generation (exact): the min-max optimum is fixed by a few rows per block (at
most m + 4 at a vertex), so for a block with more than `generation_rows` rows the solve
starts on the rows with the largest |Lambda| at a guess (the previous iterate or a
linear least-squares fit), checks every row at the solution and adds the violated ones,
until none is violated by more than `violation_tol` (scaled units). The restricted
problem is a relaxation of the full one, so its optimal value is a lower bound, and a
solution feasible for every row is optimal for the full problem.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import clarabel
import numpy as np
from numpy.typing import ArrayLike

from .sdp_problem import Problem, Solution, residual_rows

if TYPE_CHECKING:
    import scipy.sparse as sp

SQRT2 = math.sqrt(2.0)
SOLVED = clarabel.SolverStatus.Solved
STATUS_NAMES = {  # cvxpy's names, so both backends report alike
    "Solved": "optimal", "AlmostSolved": "optimal_inaccurate",
    "PrimalInfeasible": "infeasible", "AlmostPrimalInfeasible": "infeasible_inaccurate",
    "DualInfeasible": "unbounded", "AlmostDualInfeasible": "unbounded_inaccurate",
    "MaxIterations": "user_limit", "MaxTime": "user_limit",
    "NumericalError": "solver_error", "InsufficientProgress": "solver_error",
}


def _settings(equilibrate: bool) -> clarabel.DefaultSettings:
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.presolve_enable = False  # in-place data updates need it off; no row it could drop
    s.chordal_decomposition_enable = False  # one small dense PSD block: nothing to gain
    s.equilibrate_enable = equilibrate
    return s


@dataclass
class _Shape:
    """Index arrays of one problem shape: blocks, row slots per block, options."""

    key: tuple
    n_var: int
    n_row: int
    cones: list
    q: np.ndarray
    vals: np.ndarray  # COO values (G's, negated: A = -G), constants prefilled
    b: np.ndarray  # h, constants prefilled
    perm: np.ndarray  # COO -> CSC order
    A: sp.csc_matrix  # CSC holder, data overwritten per fill
    P: sp.csc_matrix
    cols_v: np.ndarray  # (E, m+3) columns of [y, y_s, t_0, t_s] per block
    eps_col: np.ndarray  # (E,) column of each block's residual bound
    slot_block: np.ndarray  # (R,) block of each residual slot
    filled: list  # per block, the row count of the last fill (its padding is zero)
    res_vals: slice
    res_b: slice
    phi_vals: slice
    phi_b: slice
    box_vals: slice
    box_b: slice


def _build_shape(key: tuple) -> _Shape:
    import scipy.sparse as sp  # here: the registry imports this module, not every user solves
    m, slots, joint, relaxation, linear_box, tiebreak, trust = key
    E = len(slots)
    k = m + 3
    n_mob = E - 1 if joint else 0
    psd = joint and relaxation == "psd" and E > 1
    tb = tiebreak > 0 and E > 1
    rho2 = trust * trust

    # ---- columns
    col = 1
    eps_col = np.zeros(E, dtype=np.int64)
    if tb:
        eps_col = np.arange(1, E + 1, dtype=np.int64)
        col = E + 1
    cols_v = np.zeros((E, k), dtype=np.int64)
    if not psd:
        cols_v[:] = col + np.arange(E * k).reshape(E, k)
        col += E * k
        cq = np.arange(col, col + n_mob, dtype=np.int64)
        col += n_mob
    else:
        base = col + np.arange(E * (m + 2)).reshape(E, m + 2)
        cols_v[:, :m] = base[:, :m]
        cols_v[:, m + 1] = base[:, m]
        cols_v[:, m + 2] = base[:, m + 1]
        col += E * (m + 2)
        s_col = {}  # (i, j), i <= j -> column of S_ij
        for j in range(E):
            for i in range(j + 1):
                s_col[i, j] = col
                col += 1
        cols_v[:, m] = [s_col[e, e] for e in range(E)]
        cq = np.array([s_col[0, j] for j in range(1, E)], dtype=np.int64)
    n_var = col
    cys, ct0, cts = cols_v[:, m], cols_v[:, m + 1], cols_v[:, m + 2]

    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []  # G values (constants; variable groups get zeros)
    h: list[np.ndarray] = []
    n_row = 0
    n_ent = 0

    def add(r: ArrayLike, c: ArrayLike, v: ArrayLike, hh: ArrayLike) -> tuple[slice, slice]:
        nonlocal n_row, n_ent
        rows.append(np.asarray(r, dtype=np.int64) + n_row)
        cols.append(np.asarray(c, dtype=np.int64))
        vals.append(np.asarray(v, dtype=float))
        h.append(np.asarray(hh, dtype=float))
        start_e, start_r = n_ent, n_row
        n_ent += len(rows[-1])
        n_row += len(h[-1])
        return slice(start_e, n_ent), slice(start_r, n_row)

    # ---- residual rows: upper (eps_e - Lambda) then lower (eps_e + Lambda), all blocks
    slot_block = np.repeat(np.arange(E), slots)
    R = len(slot_block)
    rr = np.repeat(np.arange(2 * R), k + 1)
    cc_one = np.hstack([cols_v[slot_block], eps_col[slot_block][:, None]])  # (R, k+1)
    cc = np.vstack([cc_one, cc_one]).ravel()
    vv = np.zeros((2 * R, k + 1))
    vv[:, k] = 1.0  # + eps_e
    res_vals, res_b = add(rr, cc, vv.ravel(), np.zeros(2 * R))

    # ---- phi rows (joint): eps -/+ w (t_s0 - 2 phi t_00 + phi^2 - y_s0 + 2 q_k - y_sk)
    if n_mob:
        ks = np.arange(1, E)
        pc = np.stack([np.full(n_mob, cts[0]), np.full(n_mob, ct0[0]), np.full(n_mob, cys[0]),
                       cq, cys[ks], np.zeros(n_mob, dtype=np.int64)], axis=1)  # (n_mob, 6)
        rr = np.repeat(np.arange(2 * n_mob), 6)
        vv = np.zeros((2 * n_mob, 6))
        vv[:, 5] = 1.0
        phi_vals, phi_b = add(rr, np.vstack([pc, pc]).ravel(), vv.ravel(), np.zeros(2 * n_mob))
    else:
        phi_vals = phi_b = slice(0, 0)

    # ---- box rows (19): B [y, y_s] + bb >= 0 per block
    n_box = 3 + (2 * m if linear_box else 0)
    bc = np.hstack([cols_v[:, :m], cys[:, None]])  # (E, m+1)
    rr = np.repeat(np.arange(E * n_box), m + 1)
    cc = np.repeat(bc, n_box, axis=0).ravel()
    box_vals, box_b = add(rr, cc, np.zeros(E * n_box * (m + 1)), np.ones(E * n_box))

    # ---- q bounds (23): (y_s0 + y_sk)/2 -/+ q_k >= 0
    if n_mob and not psd:
        for sign in (-1.0, 1.0):
            rr = np.repeat(np.arange(n_mob), 3)
            cc = np.stack([np.full(n_mob, cys[0]), cys[1:], cq], axis=1).ravel()
            vv = np.tile([0.5, 0.5, sign], n_mob)
            add(rr, cc, vv, np.zeros(n_mob))

    # ---- trust bounds rho^2 - y_s >= 0, rho^2 - t_s >= 0
    add(np.arange(E), cys, -np.ones(E), np.full(E, rho2))
    add(np.arange(E), cts, -np.ones(E), np.full(E, rho2))
    # ---- eps >= 0; tiebreak: eps_e >= 0, eps - eps_e >= 0
    add([0], [0], [1.0], [0.0])
    if tb:
        add(np.arange(E), eps_col, np.ones(E), np.zeros(E))
        add(np.repeat(np.arange(E), 2), np.stack([np.zeros(E, dtype=np.int64), eps_col],
                                                 axis=1).ravel(),
            np.tile([1.0, -1.0], E), np.zeros(E))
    n_nonneg = n_row
    cones: list = [clarabel.NonnegativeConeT(n_nonneg)]

    # ---- second-order cones (16): (y_s + 1, 2 y, y_s - 1), (t_s + 1, 2 t_0, t_s - 1)
    for e in range(E):
        if not psd:
            add(np.r_[0, np.arange(1, m + 1), m + 1], np.r_[cys[e], cols_v[e, :m], cys[e]],
                np.r_[1.0, np.full(m, 2.0), 1.0], np.r_[1.0, np.zeros(m), -1.0])
            cones.append(clarabel.SecondOrderConeT(m + 2))
        add([0, 1, 2], [cts[e], ct0[e], cts[e]], [1.0, 2.0, 1.0], [1.0, 0.0, -1.0])
        cones.append(clarabel.SecondOrderConeT(3))

    # ---- PSD cone [[I, Y], [Y^T, S]] (upper triangle, column-major, sqrt 2 off-diagonal)
    if psd:
        n = m + E
        psd_r: list[int] = []
        psd_c: list[int] = []
        psd_v: list[float] = []
        psd_h: list[float] = []
        ell = 0
        for j in range(n):
            for i in range(j + 1):
                if j < m:
                    psd_h.append(1.0 if i == j else 0.0)
                else:
                    psd_h.append(0.0)
                    if i < m:
                        psd_r.append(ell)
                        psd_c.append(cols_v[j - m, i])
                        psd_v.append(SQRT2)
                    else:
                        a, bb = i - m, j - m
                        psd_r.append(ell)
                        psd_c.append(s_col[a, bb])
                        psd_v.append(1.0 if a == bb else SQRT2)
                ell += 1
        add(psd_r, psd_c, psd_v, psd_h)
        cones.append(clarabel.PSDTriangleConeT(n))

    R_all = np.concatenate(rows)
    C_all = np.concatenate(cols)
    V_all = -np.concatenate(vals)  # A = -G
    perm = np.lexsort((R_all, C_all))
    indptr = np.zeros(n_var + 1, dtype=np.int64)
    np.cumsum(np.bincount(C_all, minlength=n_var), out=indptr[1:])
    A = sp.csc_matrix((V_all[perm], R_all[perm], indptr), shape=(n_row, n_var))
    q = np.zeros(n_var)
    q[0] = 1.0
    if tb:
        q[eps_col] = tiebreak
    P = sp.csc_matrix((n_var, n_var))
    return _Shape(key=key, n_var=n_var, n_row=n_row, cones=cones, q=q, vals=V_all,
                  b=np.concatenate(h), perm=perm, A=A, P=P, cols_v=cols_v, eps_col=eps_col,
                  slot_block=slot_block, filled=[-1] * E, res_vals=res_vals, res_b=res_b,
                  phi_vals=phi_vals,
                  phi_b=phi_b, box_vals=box_vals, box_b=box_b)


class ClarabelBackend:
    """Solves `Problem`s with clarabel.DefaultSolver.

    reuse: keep one solver per shape and update its data in place (needs
        equilibrate=False to stay a pure function of the inputs); else a fresh solver
        per solve.
    generation_rows: blocks with more rows than this are solved by constraint
        generation (0 disables it); see the module docstring.
    """

    def __init__(self, *, reuse: bool = True, equilibrate: bool = False,
                 generation_rows: int = 0, initial_rows: int | None = None,
                 rows_per_round: int | None = None, violation_tol: float = 1e-7) -> None:
        if reuse and equilibrate:
            raise ValueError("a reused solver keeps its first equilibration: "
                             "reuse needs equilibrate=False")
        self.reuse = reuse
        self.settings = _settings(equilibrate)
        self.generation_rows = int(generation_rows)
        self.initial_rows = initial_rows
        self.rows_per_round = rows_per_round
        self.violation_tol = float(violation_tol)
        self._shapes: dict[tuple, _Shape] = {}
        self._solvers: dict[tuple, clarabel.DefaultSolver] = {}

    @property
    def n_shapes(self) -> int:
        return len(self._shapes)

    # ------------------------------------------------------------------ one solve

    def _shape(self, problem: Problem, slots: tuple[int, ...]) -> _Shape:
        key = (problem.dim, slots, problem.joint, problem.relaxation, problem.linear_box,
               float(problem.tiebreak), float(problem.trust))
        shape = self._shapes.get(key)
        if shape is None:
            if len(self._shapes) > 256:
                self._shapes.clear()
                self._solvers.clear()
            shape = self._shapes[key] = _build_shape(key)
        return shape

    def _solve_rows(self, problem: Problem, rows: list[tuple], slots: tuple[int, ...]
                    ) -> tuple[Any, _Shape, float]:
        """One Clarabel solve on the given residual rows per block (A_e, b_e, w_e: rows
        times weights, w_e None if already weighted), padded to `slots`. Returns (clarabel
        solution, shape, seconds inside solve())."""
        m = problem.dim
        k = m + 3
        shape = self._shape(problem, slots)
        R = len(shape.slot_block)
        vals, b = shape.vals, shape.b
        # A = -G; upper row: G = [-coef, +1], lower: G = [coef, +1]; b = h = -/+ const
        res = vals[shape.res_vals].reshape(2 * R, k + 1)
        bres = b[shape.res_b]
        off = 0
        for e, ((Ae, be, w), n) in enumerate(zip(rows, slots, strict=True)):
            c = len(be)
            up, lo = res[off:off + c, :k], res[R + off:R + off + c, :k]
            bu, bl = bres[off:off + c], bres[R + off:R + off + c]
            if w is None:  # rows already weighted
                up[:] = Ae
                np.negative(Ae, out=lo)
                np.negative(be, out=bu)
                bl[:] = be
            else:
                np.multiply(Ae, w[:, None], out=up)
                np.negative(up, out=lo)
                np.multiply(be, w, out=bl)
                np.negative(bl, out=bu)
            if c < n and shape.filled[e] != c:  # masked slots: the row eps_e >= 0
                res[off + c:off + n, :k] = 0.0  # (they stay zero while c does not change)
                res[R + off + c:R + off + n, :k] = 0.0
                bres[off + c:off + n] = 0.0
                bres[R + off + c:R + off + n] = 0.0
            shape.filled[e] = c
            off += n
        n_mob = problem.n_mob
        if n_mob:
            assert problem.phi_w is not None and problem.phi_r is not None  # joint problems
            pv = vals[shape.phi_vals].reshape(2 * n_mob, 6)
            pb = b[shape.phi_b]
            for i, (wi, ph) in enumerate(zip(problem.phi_w.tolist(), problem.phi_r.tolist(),
                                             strict=True)):
                g = (wi, -2.0 * wi * ph, -wi, 2.0 * wi, -wi)  # Lambda_phi coefficients
                pv[i, :5] = g
                pv[n_mob + i, :5] = (-wi, 2.0 * wi * ph, wi, -2.0 * wi, wi)
                pb[i] = -wi * ph * ph
                pb[n_mob + i] = wi * ph * ph
        E = len(problem.blocks)
        bv = vals[shape.box_vals].reshape(E, -1, m + 1)
        bb = b[shape.box_b].reshape(E, -1)
        for e, blk in enumerate(problem.blocks):
            B, hb = blk.box_rows(problem.linear_box)
            np.negative(B, out=bv[e])
            bb[e] = hb
        data = vals[shape.perm]
        if self.reuse:
            solver = self._solvers.get(shape.key)
            if solver is None:
                shape.A.data[:] = data
                solver = clarabel.DefaultSolver(shape.P, shape.q, shape.A, b, shape.cones,
                                                self.settings)
                self._solvers[shape.key] = solver
            else:  # lists: PyO3 reads them ~3x faster than numpy arrays
                solver.update(A=data.tolist(), b=b.tolist())
        else:
            shape.A.data[:] = data
            solver = clarabel.DefaultSolver(shape.P, shape.q, shape.A, b, shape.cones,
                                            self.settings)
        # Clarabel's own solve_time also counts its setup (of a reused solver: the first
        # one's), so the time inside solve() is taken here
        t0 = time.perf_counter()
        sol = solver.solve()
        return sol, shape, time.perf_counter() - t0

    # ------------------------------------------------------------------ public

    def solve(self, problem: Problem, hint: list[np.ndarray] | None = None) -> Solution:
        """Solve `problem` (exactly: constraint generation returns the full problem's
        optimum). hint: per block a lifted vector [y, y_s, t_0, t_s] near the solution
        (the previous iterate), to pick the first working rows."""
        m = problem.dim
        n_rows = [len(blk.r) for blk in problem.blocks]
        gen = [0 < self.generation_rows < n for n in n_rows]
        # full blocks: every row, padded to a multiple of 8 slots (masked rows): the shape
        # is a function of this problem alone (a capacity grown over past epochs would
        # make the answer depend on history), and a few missing rows reuse the solver
        if not any(gen):
            rows: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = [
                (*blk.unweighted_rows(), blk.w) for blk in problem.blocks]
            sol, shape, t = self._solve_rows(problem, rows, tuple(_round_up(n) for n in n_rows))
            return self._result(problem, sol, shape, t, 1)
        full = [residual_rows(blk) for blk in problem.blocks]
        k = m + 3
        n0 = self.initial_rows or 2 * (k + 1)  # measured: fewer, cheaper rounds
        per_round = self.rows_per_round or (m + 2)
        work: list[np.ndarray | None] = []
        for e, (Ae, be) in enumerate(full):
            if not gen[e]:
                work.append(None)
                continue
            v = hint[e] if hint is not None and hint[e] is not None else _ls_guess(Ae, be)
            lam = np.abs(Ae @ v + be)
            work.append(_top(lam, min(n0, len(be))))
        solver_s = 0.0
        calls = 0
        while True:
            rows, slots = [], []
            for e, (Ae, be) in enumerate(full):
                idx = work[e]
                if idx is None:
                    rows.append((Ae, be, None))
                    slots.append(_round_up(len(be)))
                else:
                    rows.append((Ae[idx], be[idx], None))
                    slots.append(_round_up(len(idx)))
            sol, shape, t = self._solve_rows(problem, rows, tuple(slots))
            solver_s += t
            calls += 1
            if sol.status != SOLVED:
                return self._result(problem, sol, shape, solver_s, calls)
            x = np.asarray(sol.x)
            added = False
            for e, (Ae, be) in enumerate(full):
                idx = work[e]
                if idx is None:
                    continue
                v = x[shape.cols_v[e]]
                eps_e = x[shape.eps_col[e]]
                viol = np.abs(Ae @ v + be) - eps_e
                viol[idx] = -np.inf
                tol = self.violation_tol * (1.0 + abs(eps_e))
                n_viol = int(np.count_nonzero(viol > tol))
                if n_viol:
                    new = _top(viol, min(per_round, n_viol))
                    work[e] = np.concatenate([idx, new])
                    added = True
            if not added:
                return self._result(problem, sol, shape, solver_s, calls)

    def _result(self, problem: Problem, sol: Any, shape: _Shape, solver_s: float,
                calls: int) -> Solution:
        if sol.status != SOLVED:
            status = STATUS_NAMES.get(str(sol.status), str(sol.status))
            return Solution(ok=False, status=f"solver status {status}", solver_s=solver_s,
                            n_solver_calls=calls)
        status = "optimal"
        xs = sol.x
        x = np.array(xs)
        if not math.isfinite(sum(xs)):
            return Solution(ok=False, status="solver returned non-finite values",
                            solver_s=solver_s, n_solver_calls=calls)
        L = x[shape.cols_v]  # (E, m + 3), a fresh array
        return Solution(ok=True, status=status, positions=list(L[:, :problem.dim]),
                        lifted=list(L), objective=float(shape.q @ x), solver_s=solver_s,
                        n_solver_calls=calls)


def _round_up(n: int, step: int = 8) -> int:
    """Row slots for a working set of n rows (a few shapes, each built once)."""
    return -(-n // step) * step


def _top(values: np.ndarray, n: int) -> np.ndarray:
    """Indices of the n largest values, in a deterministic (sorted) order."""
    if n >= len(values):
        return np.arange(len(values))
    idx = np.argpartition(-values, n - 1)[:n]
    return np.sort(idx)


def _ls_guess(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares solution of Lambda = A v + b = 0 (the linearised TOA fix), by the
    normal equations (a guess for the first working rows only; lstsq if singular)."""
    G = A.T @ A
    try:
        return np.linalg.solve(G + 1e-12 * np.trace(G) * np.eye(len(G)), -(A.T @ b))
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(A, -b, rcond=None)[0]
