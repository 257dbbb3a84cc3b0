"""cvxpy backend of the SDP trackers (`SdpSettings.backend = "cvxpy"`): the problems of
estimators/sdp.py written with cvxpy Parameters (DPP, compiled once per shape) and solved by
Clarabel through cvxpy. Kept as the cross-check of the direct Clarabel backend; imported
only when chosen (cvxpy costs ~0.65 s and ~70 MB to import), and inside the functions
that use it, so the registry importing this module does not import cvxpy."""

from __future__ import annotations

import warnings

import numpy as np

from .sdp_problem import Problem, Solution, box_rows, residual_rows


class CvxpyProgram:
    """One compiled problem: `n_emit` emitter blocks of `cap` anchor rows each, plus (joint)
    one phi row per mobile; a single eps bounds every row (eq. 20, 22 or 24/27)."""

    def __init__(self, dim: int, n_emit: int, cap: int, joint: bool, relaxation: str,
                 linear_box: bool, trust: float, tiebreak: float = 0.0) -> None:
        import cvxpy as cp

        m, k = dim, dim + 3
        self.dim, self.n_emit, self.cap, self.joint = dim, n_emit, cap, joint
        self.n_box = 3 + (2 * m if linear_box else 0)
        self.linear_box = linear_box
        n_mob = n_emit - 1 if joint else 0
        self.n_mob = n_mob
        rho2 = trust * trust
        eps = cp.Variable(nonneg=True, name="eps")
        cons = []
        self.A = [cp.Parameter((cap, k), name=f"A{e}") for e in range(n_emit)]
        self.b = [cp.Parameter(cap, name=f"b{e}") for e in range(n_emit)]
        self.B = [cp.Parameter((self.n_box, m + 1), name=f"B{e}") for e in range(n_emit)]
        self.bb = [cp.Parameter(self.n_box, name=f"bb{e}") for e in range(n_emit)]
        # the variables: V (one row per block) for the paper's relaxation, or G and T (psd)
        self.V: cp.Variable | None = None
        self.G: cp.Variable | None = None
        self.T: cp.Variable | None = None
        blocks: list[cp.Expression]  # per block the lifted vector [y, y_s, t_0, t_s]
        if relaxation == "psd" and n_mob > 0:
            n = m + 1 + n_mob
            G = cp.Variable((n, n), PSD=True, name="G")
            T = cp.Variable((n_emit, 2), name="T")
            cons.append(G[:m, :m] == np.eye(m))
            blocks = [cp.hstack([G[:m, m + e], G[m + e:m + e + 1, m + e], T[e, :]])
                      for e in range(n_emit)]
            ps = cp.diag(G)[m:]
            cons += [ps <= rho2]
            psz, q = ps[1:], G[m, m + 1:]
            self.G, self.T = G, T
            for e in range(n_emit):
                cons.append(cp.SOC(T[e, 1] + 1, cp.hstack([2 * T[e, 0], T[e, 1] - 1])))
            cons.append(T[:, 1] <= rho2)
        else:
            V = cp.Variable((n_emit, k), name="V")
            blocks = [V[e] for e in range(n_emit)]
            for e in range(n_emit):
                cons.append(cp.SOC(V[e, m] + 1, cp.hstack([2 * V[e, :m], V[e, m] - 1])))
                cons.append(cp.SOC(V[e, m + 2] + 1,
                                   cp.hstack([2 * V[e, m + 1], V[e, m + 2] - 1])))
            cons += [V[:, m] <= rho2, V[:, m + 2] <= rho2]
            self.V = V
            if n_mob > 0:
                q = cp.Variable(n_mob, name="q")
                psz = V[1:, m]
                half = (V[0, m] + psz) / 2  # eq. (23)
                cons += [q <= half, q >= -half]
        self.blocks = blocks
        objective = eps
        eps_e: cp.Variable | list[cp.Variable]  # the bound of block e's rows
        if tiebreak > 0 and n_emit > 1:
            # per-block bounds eps_e <= eps, nudged down: picks each block's own min-max
            # point inside the shared-eps optimal set (else the non-binding block is free).
            eps_e = cp.Variable(n_emit, nonneg=True, name="eps_e")
            cons.append(eps_e <= eps)
            objective = eps + tiebreak * cp.sum(eps_e)
        else:
            eps_e = [eps] * n_emit
        for e in range(n_emit):
            res = self.A[e] @ blocks[e] + self.b[e]
            cons += [res <= eps_e[e], res >= -eps_e[e]]
            cons.append(self.B[e] @ blocks[e][:m + 1] + self.bb[e] >= 0)
        if n_mob > 0:
            self.Py = cp.Parameter((n_mob, k), name="Py")
            self.wz = cp.Parameter(n_mob, name="wz")
            self.wq = cp.Parameter(n_mob, name="wq")
            self.bphi = cp.Parameter(n_mob, name="bphi")
            phi = (self.Py @ blocks[0] + cp.multiply(self.wz, psz) + cp.multiply(self.wq, q)
                   + self.bphi)
            cons += [phi <= eps, phi >= -eps]
        self.problem = cp.Problem(cp.Minimize(objective), cons)

    def fill(self, problem: Problem) -> None:
        """Set every Parameter from numpy (no recompilation); rows beyond a block's count
        are zero rows (|0| <= eps), a phi weight 0 masks its row."""
        m, cap = self.dim, self.cap
        for e, blk in enumerate(problem.blocks):
            A = np.zeros((cap, m + 3))
            b = np.zeros(cap)
            if blk.active:
                Ab, bb = residual_rows(blk)
                A[:len(bb)] = Ab
                b[:len(bb)] = bb
            self.A[e].value = A
            self.b[e].value = b
            B, hb = box_rows(blk.box, m, self.linear_box)
            self.B[e].value = B
            self.bb[e].value = hb
        if self.n_mob > 0:
            w, phi = problem.phi_w, problem.phi_r
            assert w is not None and phi is not None  # a joint problem has its phi rows
            Py = np.zeros((self.n_mob, m + 3))
            Py[:, m] = -w
            Py[:, m + 1] = -2.0 * w * phi
            Py[:, m + 2] = w
            self.Py.value = Py
            self.wz.value = -w
            self.wq.value = 2.0 * w
            self.bphi.value = w * phi ** 2

    def lifted(self) -> list[np.ndarray]:
        """Per block [y, y_s, t_0, t_s] at the solution."""
        m = self.dim
        if self.V is not None:
            V = self.V.value
            assert V is not None  # called after a solve
            return [np.array(V[e], float) for e in range(self.n_emit)]
        assert self.G is not None and self.T is not None
        G, T = self.G.value, self.T.value
        assert G is not None and T is not None  # called after a solve
        return [np.r_[G[:m, m + e], G[m + e, m + e], T[e]] for e in range(self.n_emit)]

    def solve(self) -> Solution:
        import cvxpy as cp

        try:
            with warnings.catch_warnings():  # "may be inaccurate": handled via the status
                warnings.simplefilter("ignore", UserWarning)
                self.problem.solve(solver=cp.CLARABEL, warm_start=False)
        except (cp.error.SolverError, ValueError, ArithmeticError) as exc:
            return Solution(ok=False, status=f"solver error: {type(exc).__name__}: {exc}",
                            n_solver_calls=1)
        st = self.problem.solver_stats
        t = float(st.solve_time or 0.0) if st is not None else 0.0
        status = self.problem.status
        if status != cp.OPTIMAL:
            return Solution(ok=False, status=f"solver status {status}", solver_s=t,
                            n_solver_calls=1)
        lifted = self.lifted()
        if not all(np.all(np.isfinite(v)) for v in lifted):
            return Solution(ok=False, status="solver returned non-finite values",
                            solver_s=t, n_solver_calls=1)
        return Solution(ok=True, status=status, positions=[v[:self.dim].copy() for v in lifted],
                        lifted=lifted, objective=float(self.problem.value), solver_s=t,
                        n_solver_calls=1)


class CvxpyBackend:
    """Solves `Problem`s through cvxpy: one DPP program per shape (blocks, row capacity),
    compiled once; the capacity grows (one recompile) when more rows arrive than ever.
    Every solve starts a fresh Clarabel solver (warm_start=False): cvxpy would otherwise
    update the previous solver in place, keeping its first equilibration, and the answer
    would depend on what was solved before."""

    def __init__(self, capacity: int = 0) -> None:
        self.capacity = int(capacity)
        self.programs: dict[tuple, CvxpyProgram] = {}

    @property
    def n_shapes(self) -> int:
        return len(self.programs)

    def solve(self, problem: Problem, hint: list[np.ndarray] | None = None) -> Solution:
        need = max((len(b.r) for b in problem.blocks), default=0)
        self.capacity = max(self.capacity, need)
        n = len(problem.blocks)
        key = (problem.dim, n, self.capacity, problem.joint, problem.relaxation,
               problem.linear_box, float(problem.trust), float(problem.tiebreak))
        prog = self.programs.get(key)
        if prog is None:
            prog = self.programs[key] = CvxpyProgram(
                problem.dim, n, self.capacity, problem.joint,
                problem.relaxation if problem.joint else "paper", problem.linear_box,
                problem.trust, problem.tiebreak if problem.joint else 0.0)
        prog.fill(problem)
        return prog.solve()
