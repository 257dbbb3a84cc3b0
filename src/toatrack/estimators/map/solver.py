"""The MAP of one epoch: the state and the emitters' offsets under a Gaussian prior and the
scenario's exact per-TOA likelihood.

    minimise  0.5 |x - mu|^2_Lam + 0.5 sum_e bprec_e (b_e - b_mean_e)^2
              + sum_i nll(r_i - b_e(i) - d_i(x); d_i)

by Newton steps (exact gradient; the likelihood's curvature in the residual plus the
ranges' own curvature when that keeps the matrix positive definite, else Gauss-Newton),
a backtracking line search, warm-started. The matrix at the end is the posterior
information over (state, offsets).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..likelihood import Likelihood
from .rows import Rows
from .state import StateLayout


@dataclass(frozen=True, eq=False)
class Fit:
    """The end of one MAP fit."""

    x: np.ndarray  # the state (ns,)
    b: np.ndarray  # the emitters' offsets (E,)
    H: np.ndarray  # information over (state, offsets) (nv, nv)
    e: np.ndarray  # residuals of the rows (n,)
    d: np.ndarray  # distances (n,)
    u: np.ndarray  # unit vectors receiver -> emitter (n, m)
    Je: np.ndarray  # d e / d (state, offsets) (n, nv)


@dataclass(frozen=True, eq=False)
class Prior:
    """The Gaussian prior of a fit: mean, information, offsets' precisions."""

    mu: np.ndarray
    Lam: np.ndarray
    bprec: np.ndarray

    @classmethod
    def of(cls, mu: np.ndarray, P: np.ndarray, bprec: np.ndarray) -> Prior:
        Lam = np.linalg.inv(P)
        return cls(mu, 0.5 * (Lam + Lam.T), bprec)


class MapSolver:
    """Geometry, residual statistics and the Newton fit for one state layout."""

    def __init__(self, layout: StateLayout, lik: Likelihood, iterations: int,
                 tolerance: float):
        self.L = layout
        self.lik = lik
        self.iterations = iterations
        self.tolerance = tolerance
        self._eye_m = np.eye(layout.m)
        self.newton_iterations = 0  # diagnostics: Newton steps taken since construction

    # ------------------------------------------------------------------ geometry

    def geometry(self, rows: Rows, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances d (n,), unit vectors u (n, m) from receiver to emitter."""
        L = self.L
        pos = x[:L.vc].reshape(L.nslot, L.m)
        diff = pos[rows.slot_e] - rows.X
        ph = rows.phi_idx
        if len(ph):
            diff[ph] = pos[0] - pos[rows.slot_r[ph]]
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        u = diff / np.maximum(d, 1e-9)[:, None]
        return d, u

    def jacobian_e(self, rows: Rows, u: np.ndarray) -> np.ndarray:
        """d e_i / d (state, offsets) for e = r - b - d: (n, nv)."""
        n = len(rows)
        J = np.zeros((n, self.L.nv))
        J[rows.ridx, rows.ce] = -u
        ph = rows.phi_idx
        if len(ph):
            J[rows.ridx[ph], rows.cr[ph]] = u[ph]
        J[rows.ridx[:, 0], rows.bcol] = -1.0
        return J

    def row_variance(self, rows: Rows, u: np.ndarray, C: np.ndarray,
                     Je: np.ndarray | None = None) -> np.ndarray:
        """Variance of each row's residual from the state (and offset) uncertainty C. A phi
        row whose target and mobile (nearly) coincide gets the trace of their relative
        covariance (|y - z| has no direction there)."""
        n = C.shape[0]
        J = (self.jacobian_e(rows, u) if Je is None else Je)[:, :n]
        var = ((J @ C) * J).sum(axis=1)
        m = self.L.m
        if len(rows.phi_idx):
            dg = np.diag(C)
            ty = float(dg[:m].sum())
            for i in rows.phi_idx:
                c = int(rows.slot_r[i]) * m
                rel = ty + float(dg[c:c + m].sum()) - 2.0 * float(np.trace(C[:m, c:c + m]))
                var[i] = max(var[i], rel)
        return var

    def residuals(self, rows: Rows, x: np.ndarray, b: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(e, d, u) of every row at (x, b)."""
        d, u = self.geometry(rows, x)
        return rows.r - b[rows.bcol - self.L.ns] - d, d, u

    # ------------------------------------------------------------------ offsets at the prediction

    def offsets_gate(self, rows: Rows, d: np.ndarray, var: np.ndarray, keep: np.ndarray,
                     gate: float) -> tuple[np.ndarray, np.ndarray]:
        """Each emitter's offset at the prediction, and every row's normal score there
        (its variance `var` included): the median over the kept rows of each row's offset
        if its noise were its median, if that leaves them all within the gate; else the
        candidate (each row's offset if its noise were its mean, or zero) with the least
        truncated squared score, refined to the MLE of the rows it puts within the gate."""
        lik, ns = self.lik, self.L.ns
        c0 = rows.r - d
        b = np.zeros(self.L.nslot)
        groups = [(e_i, np.flatnonzero((rows.emitter == e_i) & keep))
                  for e_i in np.unique(rows.emitter[keep])]
        for e_i, sel in groups:  # each row's offset if its noise were its median
            b[e_i] = float(np.median(c0[sel] - lik.median(d[sel])))
        z = lik.score(c0 - b[rows.bcol - ns], d, var)
        for e_i, sel in groups:
            if np.all(np.abs(z[sel]) < gate):
                continue
            ce, de, ve = c0[sel], d[sel], var[sel]
            cand = np.concatenate([ce - lik.mean(de), ce])
            zc = lik.score(ce[None, :] - cand[:, None], de[None, :], ve[None, :])
            cost = np.minimum(zc * zc, gate * gate).sum(axis=1)
            best = int(np.argmin(cost))
            inl = np.abs(zc[best]) < gate
            be = float(cand[best])
            if inl.any():
                be = self.offset_mle(ce[inl], de[inl], be)
            b[e_i] = be
            allr = np.flatnonzero(rows.emitter == e_i)
            z[allr] = lik.score(c0[allr] - be, d[allr], var[allr])
        return b, z

    def offset_mle(self, c: np.ndarray, d: np.ndarray, b: float) -> float:
        """argmin_b sum nll(c - b; d) from b, to a centimetre (convex: Newton steps,
        halved while the sum grows)."""
        lik = self.lik
        f, g_e, _, h = lik.terms(c - b, d)
        fs = float(f.sum())
        for _ in range(4):
            step = float(g_e.sum() / h.sum())
            for _ls in range(6):
                fn, gn, _, hn = lik.terms(c - b - step, d)
                if fn.sum() <= fs:
                    break
                step *= 0.5
            else:
                break
            b += step
            fs, g_e, h = float(fn.sum()), gn, hn
            if abs(step) < 1e-2:
                break
        return b

    # ------------------------------------------------------------------ the fit

    def _objective(self, rows: Rows, xs: np.ndarray, b: np.ndarray, prior: Prior
                   ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray, np.ndarray]:
        e, d, u = self.residuals(rows, xs, b)
        nll, g_e, g_d, h = self.lik.terms(e, d)
        dx = xs - prior.mu
        db = b - rows.b_mean
        F = (0.5 * dx @ prior.Lam @ dx + 0.5 * float(np.sum(prior.bprec * db * db))
             + float(nll.sum()))
        return F, d, u, e, g_e, g_d, h

    def _information(self, Je: np.ndarray, h: np.ndarray, prior: Prior) -> np.ndarray:
        ns = self.L.ns
        H = (Je * h[:, None]).T @ Je
        H[:ns, :ns] += prior.Lam
        H[ns:, ns:] += np.diag(prior.bprec)
        return H

    def fit(self, rows: Rows, prior: Prior, xs: np.ndarray, b: np.ndarray) -> Fit:
        """Newton MAP over (state, offsets) from (xs, b); a step shorter than the
        tolerance is taken without a new evaluation (its residuals linearised)."""
        ns = self.L.ns
        F, d, u, e, g_e, g_d, h = self._objective(rows, xs, b, prior)
        Je: np.ndarray | None = None
        H: np.ndarray | None = None
        for _ in range(self.iterations):
            Je = self.jacobian_e(rows, u)
            grad = Je.T @ g_e
            if g_d.any():
                grad[:ns] -= Je[:, :ns].T @ g_d  # d d / d x = -d e / d x on the state
            grad[:ns] += prior.Lam @ (xs - prior.mu)
            grad[ns:] += prior.bprec * (b - rows.b_mean)
            H = self._information(Je, h, prior)
            step = self._newton_step(rows, H, grad, Je, d, g_d - g_e)
            if step is None:
                break
            self.newton_iterations += 1
            if float(np.sqrt(step[:ns] @ step[:ns])) < self.tolerance:
                xs, b = xs + step[:ns], b + step[ns:]
                e = e + Je @ step
                break
            accepted = self._line_search(rows, prior, xs, b, step, F)
            if accepted is None:
                break
            xs, b, (F, d, u, e, g_e, g_d, h) = accepted
        if H is None or Je is None:
            Je = self.jacobian_e(rows, u)
            H = self._information(Je, h, prior)
        return Fit(xs, b, H, e, d, u, Je)

    def _line_search(self, rows: Rows, prior: Prior, xs: np.ndarray, b: np.ndarray,
                     step: np.ndarray, F: float) -> tuple | None:
        """Backtracking: the first halving of `step` that does not raise the objective."""
        ns = self.L.ns
        t = 1.0
        for _ls in range(8):
            xn, bn = xs + t * step[:ns], b + t * step[ns:]
            ev = self._objective(rows, xn, bn, prior)
            if ev[0] <= F + 1e-12 * abs(F):
                return xn, bn, ev
            t *= 0.5
        return None

    def _newton_step(self, rows: Rows, H: np.ndarray, grad: np.ndarray, Je: np.ndarray,
                     d: np.ndarray, coef: np.ndarray) -> np.ndarray | None:
        """Newton step with the ranges' curvature sum_i coef_i d^2 d_i / dx^2 added to the
        Gauss-Newton matrix H (coef_i = d nll_i / d d_i), if that stays positive definite;
        else the Gauss-Newton step. d^2 d_i / dx^2 = (S_i^T S_i - D_i^T D_i) / d_i with S_i
        the (emitter - receiver) position selector and D_i = d d_i / dx."""
        nb = self.L.vc
        w = coef / np.maximum(d, 1e-9)
        Jd = Je[:, :nb]  # = -D_i on the positions (the sign cancels in D^T D)
        Sw = (rows.sel.T * w) @ rows.sel  # slots x slots
        K = np.kron(Sw, self._eye_m) - (Jd * w[:, None]).T @ Jd
        Hn = H.copy()
        Hn[:nb, :nb] += K
        for M in (Hn, H):
            try:
                np.linalg.cholesky(M)
            except np.linalg.LinAlgError:
                continue
            return -np.linalg.solve(M, grad)
        return None


def inverse(H: np.ndarray) -> np.ndarray:
    """H^-1, or its pseudo-inverse when H is singular."""
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(H)
