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
class Geometry:
    """The rows' distances at a state and what the likelihood needs of them."""

    d: np.ndarray  # (n,) modelled distance of each row (the residual is r - b - d)
    u: np.ndarray  # (n, m) d d / d (emitter position) (a unit vector unless linearised)
    scale_d: np.ndarray  # (n,) the distance that sets each row's noise scale
    extra: np.ndarray | float  # (n,) linearisation error variance of each row (or 0.0)
    linear: np.ndarray  # (n,) bool: the row's distance is linear in the state


@dataclass(frozen=True, eq=False)
class Fit:
    """The end of one MAP fit."""

    x: np.ndarray  # the state (ns,)
    b: np.ndarray  # the emitters' offsets (E,)
    H: np.ndarray  # information over (state, offsets) (nv, nv)
    e: np.ndarray  # residuals of the rows (n,)
    g: Geometry  # the rows' geometry at x
    Je: np.ndarray  # d e / d (state, offsets) (n, nv)


@dataclass(frozen=True, eq=False)
class PhiLinearisation:
    """Statistical linear regression of each mobile's phi distance |y - z_k| under the
    prior N(mu_rel, C_rel) of y - z_k (unscented points): |y - z_k| ~ mean + A (y - z_k -
    mu_rel) + N(0, omega). Used for a mobile closer to the target than `ratio` x the
    relative std: there the distance is not differentiable within the uncertainty (a
    mobile on the target), the exact Jacobian points in an arbitrary direction and a
    Gauss-Newton fit puts the full row information along it (Example 1 after capture: the
    target pulled onto the mobile at NEES 30-50; the intercept law in 3-D: the height run
    away). The regression's slope shrinks and its error variance grows as the mobile
    nears the target, so the row says what it knows: the target is near the mobile."""

    slots: frozenset[int]  # mobile slots linearised
    A: np.ndarray  # (nslot, m)
    mean: np.ndarray  # (nslot,)
    mu_rel: np.ndarray  # (nslot, m)
    omega: np.ndarray  # (nslot,)

    @classmethod
    def of(cls, layout: StateLayout, mu: np.ndarray, P: np.ndarray, ratio: float
           ) -> PhiLinearisation:
        m, ns = layout.m, layout.nslot
        A, mean = np.zeros((ns, m)), np.zeros(ns)
        mu_rel, omega = np.zeros((ns, m)), np.zeros(ns)
        slots = set()
        for k in range(1, ns):
            c = k * m
            mr = mu[:m] - mu[c:c + m]
            C = P[:m, :m] + P[c:c + m, c:c + m] - P[:m, c:c + m] - P[c:c + m, :m]
            C = 0.5 * (C + C.T)
            if float(mr @ mr) >= ratio * ratio * max(float(np.trace(C)), 0.0):
                continue
            reg = _regression(mr, C)
            if reg is None:
                continue
            slots.add(k)
            A[k], mean[k], omega[k] = reg
            mu_rel[k] = mr
        return cls(frozenset(slots), A, mean, mu_rel, omega)


def _regression(mu: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, float, float] | None:
    """(slope, mean, error variance) of |X| on X ~ N(mu, C), from unscented points."""
    m = len(mu)
    kappa = max(3.0 - m, 0.0)
    try:
        Lc = np.linalg.cholesky((m + kappa) * C)
    except np.linalg.LinAlgError:
        return None
    pts = np.vstack([mu, mu + Lc.T, mu - Lc.T])
    w = np.full(2 * m + 1, 0.5 / (m + kappa))
    w[0] = kappa / (m + kappa)
    f = np.sqrt(np.einsum("ij,ij->i", pts, pts))
    mean = float(w @ f)
    dx, df = pts - mu, f - mean
    cov_xf = (w * df) @ dx
    A = np.linalg.solve(C, cov_xf)
    omega = max(float(w @ (df * df)) - float(A @ C @ A), 0.0)
    return A, mean, omega


@dataclass(frozen=True, eq=False)
class Prior:
    """The Gaussian prior of a fit: mean, covariance, information, the offsets'
    precisions, and the phi rows' linearisation under it."""

    mu: np.ndarray
    P: np.ndarray
    Lam: np.ndarray
    bprec: np.ndarray
    phi: PhiLinearisation

    @classmethod
    def of(cls, layout: StateLayout, mu: np.ndarray, P: np.ndarray, bprec: np.ndarray,
           phi_ratio: float) -> Prior:
        Lam = np.linalg.inv(P)
        return cls(mu, P, 0.5 * (Lam + Lam.T), bprec,
                   PhiLinearisation.of(layout, mu, P, phi_ratio))


    def relinearised(self, layout: StateLayout, x: np.ndarray, C: np.ndarray, ratio: float
                     ) -> Prior:
        """The same prior with the phi rows linearised under N(x, C) (a posterior)."""
        return Prior(self.mu, self.P, self.Lam, self.bprec,
                     PhiLinearisation.of(layout, x, C, ratio))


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

    def geometry(self, rows: Rows, x: np.ndarray, prior: Prior) -> Geometry:
        """The rows' distances at x: |emitter - receiver|, or a linearised phi row's
        regression (prior.phi)."""
        L = self.L
        pos = x[:L.vc].reshape(L.nslot, L.m)
        diff = pos[rows.slot_e] - rows.X
        ph = rows.phi_idx
        if len(ph):
            diff[ph] = pos[0] - pos[rows.slot_r[ph]]
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        u = diff / np.maximum(d, 1e-9)[:, None]
        lin = np.zeros(len(rows), bool)
        if not prior.phi.slots or not len(ph):
            return Geometry(d, u, d, 0.0, lin)
        scale_d, extra = d.copy(), np.zeros(len(rows))
        P = prior.phi
        for i in ph:
            k = int(rows.slot_r[i])
            if k in P.slots:
                lin[i] = True
                u[i] = P.A[k]
                d[i] = P.mean[k] + float(P.A[k] @ (diff[i] - P.mu_rel[k]))
                scale_d[i], extra[i] = P.mean[k], P.omega[k]
        return Geometry(d, u, scale_d, extra, lin)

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
        """Variance of each row's residual from the state (and offset) uncertainty C."""
        n = C.shape[0]
        J = (self.jacobian_e(rows, u) if Je is None else Je)[:, :n]
        return ((J @ C) * J).sum(axis=1)

    def residuals(self, rows: Rows, x: np.ndarray, b: np.ndarray, prior: Prior
                  ) -> tuple[np.ndarray, Geometry]:
        """(e, geometry) of every row at (x, b)."""
        g = self.geometry(rows, x, prior)
        return rows.r - b[rows.bcol - self.L.ns] - g.d, g

    def scores(self, rows: Rows, x: np.ndarray, b: np.ndarray, C: np.ndarray,
               prior: Prior) -> np.ndarray:
        """Every row's normal score at (x, b) with the state uncertainty C."""
        e, g = self.residuals(rows, x, b, prior)
        return self.lik.score(e, g.scale_d, self.row_variance(rows, g.u, C) + g.extra)

    def fit_scores(self, rows: Rows, fit: Fit, C: np.ndarray) -> np.ndarray:
        """The fitted rows' normal scores with the posterior covariance C."""
        g = fit.g
        return self.lik.score(fit.e, g.scale_d,
                              self.row_variance(rows, g.u, C, fit.Je) + g.extra)

    # ------------------------------------------------------------------ offsets at the prediction

    def offsets_gate(self, rows: Rows, prior: Prior, keep: np.ndarray, gate: float
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Each emitter's offset at the prediction, and every row's normal score there
        (the prediction's variance along the row included): the median over the kept
        rows of each row's offset if its noise were its median, if that leaves them all
        within the gate; else the candidate (each row's offset if its noise were its mean,
        or zero) with the least truncated squared score, refined to the MLE of the rows it
        puts within the gate."""
        lik, ns = self.lik, self.L.ns
        g = self.geometry(rows, prior.mu, prior)
        var = self.row_variance(rows, g.u, prior.P) + g.extra
        c0, ds = rows.r - g.d, g.scale_d
        b = np.zeros(self.L.nslot)
        groups = [(e_i, np.flatnonzero((rows.emitter == e_i) & keep))
                  for e_i in np.unique(rows.emitter[keep])]
        for e_i, sel in groups:  # each row's offset if its noise were its median
            b[e_i] = float(np.median(c0[sel] - lik.median(ds[sel])))
        z = lik.score(c0 - b[rows.bcol - ns], ds, var)
        for e_i, sel in groups:
            if np.all(np.abs(z[sel]) < gate):
                continue
            ce, de, ve = c0[sel], ds[sel], var[sel]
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
            z[allr] = lik.score(c0[allr] - be, ds[allr], var[allr])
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
                   ) -> tuple[float, Geometry, np.ndarray, np.ndarray, np.ndarray,
                              np.ndarray]:
        e, g = self.residuals(rows, xs, b, prior)
        nll, g_e, g_d, h = self.lik.terms(e, g.scale_d, g.extra)
        if g.linear.any():
            g_d[g.linear] = 0.0  # a linearised row's noise scale is fixed
        dx = xs - prior.mu
        db = b - rows.b_mean
        F = (0.5 * dx @ prior.Lam @ dx + 0.5 * float(np.sum(prior.bprec * db * db))
             + float(nll.sum()))
        return F, g, e, g_e, g_d, h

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
        F, g, e, g_e, g_d, h = self._objective(rows, xs, b, prior)
        Je: np.ndarray | None = None
        H: np.ndarray | None = None
        for _ in range(self.iterations):
            Je = self.jacobian_e(rows, g.u)
            grad = Je.T @ g_e
            if g_d.any():
                grad[:ns] -= Je[:, :ns].T @ g_d  # d d / d x = -d e / d x on the state
            grad[:ns] += prior.Lam @ (xs - prior.mu)
            grad[ns:] += prior.bprec * (b - rows.b_mean)
            H = self._information(Je, h, prior)
            step = self._newton_step(rows, H, grad, Je, g, g_d - g_e)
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
            xs, b, (F, g, e, g_e, g_d, h) = accepted
        if H is None or Je is None:
            Je = self.jacobian_e(rows, g.u)
            H = self._information(Je, h, prior)
        return Fit(xs, b, H, e, g, Je)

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
                     g: Geometry, coef: np.ndarray) -> np.ndarray | None:
        """Newton step with the ranges' curvature sum_i coef_i d^2 d_i / dx^2 added to the
        Gauss-Newton matrix H (coef_i = d nll_i / d d_i), if that stays positive definite;
        else the Gauss-Newton step. d^2 d_i / dx^2 = (S_i^T S_i - D_i^T D_i) / d_i with S_i
        the (emitter - receiver) position selector and D_i = d d_i / dx."""
        nb = self.L.vc
        w = np.where(g.linear, 0.0, coef / np.maximum(g.d, 1e-9))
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
