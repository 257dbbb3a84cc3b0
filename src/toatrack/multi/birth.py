"""Measurement-driven birth: new tracks from the anchor TOAs no track took.

A new emitter leaves one TOA at (nearly) every anchor, all of one unknown emission offset.
Minimal tuples, one TOA at each of m + 2 base anchors (the anchors with the fewest
unassigned TOAs, in a non-degenerate layout), are solved in closed form (the spherical
intersection, linear in [y, b, |y|^2 - b^2]) and polished by two Gauss-Newton steps on the
noise model's median; each candidate is verified at every other anchor (the TOA with the
smallest normal score, the candidate's own uncertainty included). Candidates with TOAs at
`birth_min_fraction` of the receivers heard are refined by the TDOA fix on their inliers
(estimators/kalman.tdoa_fix) and re-verified; disjoint ones are born, best first.

Two scans (`birth_scans = 2`, the default): a candidate is born only if one of the previous
epoch's candidates (every refined one above `birth_min_evidence`, born or not) lies within
`birth_speed * dt` plus `birth_gate` standard deviations of it. At the start, four emitters
and their false TOAs give candidates made of TOAs of several emitters (the offsets are
free per tuple) that are as evident in one epoch as the true ones, and born first they take
the true ones' TOAs; their TOAs come from emissions with independent offsets, so they do
not recur where they were, while an emitter does.

A target missed at a base anchor is found at a later epoch (new draws). `tuples` counts the
association hypotheses evaluated (minimal tuples solved).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..estimators.kalman import tdoa_fix
from ..estimators.likelihood import Likelihood
from .associate import Context, Scan, evidence
from .toalik import median_error
from .tracks import Prior


@dataclass
class Birth:
    position: np.ndarray
    cov: np.ndarray  # (m, m)
    rows: np.ndarray  # scan rows of the new track
    offset: float
    log_evidence: float  # its TOAs as one emission against clutter (associate.evidence)


@dataclass
class Candidates:
    """The refined candidates of an epoch (born or not): where the next epoch looks for
    their recurrence (two-scan birth)."""

    positions: np.ndarray  # (n, m)
    covs: np.ndarray  # (n, m, m)


def _base_anchors(counts: dict[int, int], positions: np.ndarray, m: int,
                  avoid: set[int]) -> list[int] | None:
    """m + 2 receivers with the fewest rows whose positions span m dimensions (those in
    `avoid` last)."""
    order = sorted(counts, key=lambda i: (i in avoid, counts[i], i))
    chosen: list[int] = []
    for i in order:
        trial = chosen + [i]
        if len(trial) >= m + 1:
            P = positions[trial]
            if np.linalg.matrix_rank(P[1:] - P[0], tol=1e-6) < m:
                continue
        chosen = trial
        if len(chosen) == m + 2:
            return chosen
    return None


def _solve(A: np.ndarray, rho: np.ndarray, lik: Likelihood, iters: int = 2
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batch closed form + Gauss-Newton for tuples: A (T, k, m) receivers, rho (T, k),
    k >= m + 2.
    Returns (y (T, m), b (T,), ok (T,))."""
    T, k, m = A.shape
    c = A.mean(axis=1, keepdims=True)
    Ac = A - c
    M = np.concatenate([-2.0 * Ac, 2.0 * rho[:, :, None], np.ones((T, k, 1))], axis=2)
    rhs = rho * rho - (Ac * Ac).sum(axis=2)
    with np.errstate(all="ignore"):
        if k > m + 2:  # least squares through the normal equations
            rhs = np.einsum("tki,tk->ti", M, rhs)[:, :, None]
            M = np.einsum("tki,tkj->tij", M, M)
        else:
            rhs = rhs[:, :, None]
        ok = np.abs(np.linalg.det(M)) > 1e-12
        sol = np.zeros((T, m + 2))
        if ok.any():
            sol[ok] = np.linalg.solve(M[ok], rhs[ok])[:, :, 0]
        y, b = sol[:, :m], sol[:, m]
        for _ in range(iters):
            diff = y[:, None, :] - Ac
            d = np.maximum(np.sqrt((diff * diff).sum(axis=2)), 1e-9)
            r = rho - b[:, None] - d - median_error(lik, d)
            J = np.concatenate([diff / d[:, :, None], np.ones((T, k, 1))], axis=2)
            JtJ = np.einsum("tki,tkj->tij", J, J) + 1e-9 * np.eye(m + 1)
            step = np.linalg.solve(JtJ, np.einsum("tki,tk->ti", J, r)[:, :, None])[:, :, 0]
            y, b = y + step[:, :m], b + step[:, m]
    ok &= np.isfinite(y).all(axis=1) & np.isfinite(b)
    return y + c[:, 0, :], b, ok


def _fix_cov(lik: Likelihood, pos: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Position-and-offset covariance of a fix from rows at `pos` (k, m): (J' W J)^-1."""
    diff = y - pos
    d = np.maximum(np.linalg.norm(diff, axis=1), 1e-9)
    J = np.hstack([diff / d[:, None], np.ones((len(pos), 1))])
    W = 1.0 / np.asarray(lik.variance(d), float)
    return np.linalg.pinv((J * W[:, None]).T @ J)


def _verify(ctx: Context, scan: Scan, pool: np.ndarray, y: np.ndarray, b: np.ndarray,
            extra: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """For candidates (T,) the pool row of each receiver with the smallest |score| (-1 if
    none within `gate`), (T, R), and each candidate's truncated cost (T,)."""
    R = len(scan.receivers)
    recv = scan.row_receiver[pool]
    diff = y[:, None, :] - scan.positions[recv][None, :, :]
    d = np.sqrt((diff * diff).sum(axis=2))
    z = np.abs(ctx.lik.score(scan.rho[pool][None, :] - b[:, None] - d, d,
                             extra[:, None] + 0.0 * d))
    best = np.full((len(y), R), -1, int)
    cost = np.full(len(y), 0.0)
    for r in np.unique(recv):
        cols = np.flatnonzero(recv == r)
        j = np.argmin(z[:, cols], axis=1)
        zmin = z[np.arange(len(y)), cols[j]]
        inl = zmin <= gate
        best[inl, r] = pool[cols[j[inl]]]
        cost += np.minimum(zmin, gate) ** 2
    missing = R - len(np.unique(recv))
    return best, cost + missing * gate * gate


def find_births(ctx: Context, scan: Scan, pool: np.ndarray, dim: int, min_rows: int,
                region: tuple[np.ndarray, np.ndarray], previous: Candidates | None = None,
                dt: float = 0.0) -> tuple[list[Birth], int, Candidates]:
    """New tracks from the anchor rows `pool` (module docstring); (births, tuples solved,
    this epoch's candidates for the next). Each round is followed by one on other base
    anchors (up to `birth_rounds`): several emitters appear at once at start-up, and one
    missed at a base anchor of a round (or whose TOA there a track took) is found by the
    next. With `birth_scans = 2` only candidates near one of `previous` are born."""
    pool = pool[scan.is_anchor[scan.row_receiver[pool]]]
    births: list[Birth] = []
    seen: list[Birth] = []
    tuples = 0
    avoid: set[int] = set()
    two = ctx.settings.birth_scans >= 2
    if two and previous is None:  # nothing to recur from: this epoch only finds candidates
        previous = Candidates(np.zeros((0, dim)), np.zeros((0, dim, dim)))
    for _ in range(ctx.settings.birth_rounds):
        found, n, base, cands = _round(ctx, scan, pool, dim, min_rows, region, avoid,
                                       previous if two else None, dt)
        tuples += n
        births += found
        seen += cands
        if not base:
            break
        taken = {r for b in found for r in b.rows.tolist()}
        pool = np.array([r for r in pool.tolist() if r not in taken], int)
        avoid |= set(base)
    if seen:
        cur = Candidates(np.array([b.position for b in seen]), np.array([b.cov for b in seen]))
    else:
        cur = Candidates(np.zeros((0, dim)), np.zeros((0, dim, dim)))
    return births, tuples, cur


def _recurs(ctx: Context, birth: Birth, previous: Candidates, dt: float) -> bool:
    """A candidate of the previous epoch within reach of `birth` (module docstring)."""
    if len(previous.positions) == 0:
        return False
    S = ctx.settings
    d = np.linalg.norm(previous.positions - birth.position[None, :], axis=1)
    sd = np.sqrt(np.trace(previous.covs + birth.cov[None], axis1=1, axis2=2))
    return bool(np.any(d <= S.birth_speed * dt + S.birth_gate * sd))


def _round(ctx: Context, scan: Scan, pool: np.ndarray, dim: int, min_rows: int,
           region: tuple[np.ndarray, np.ndarray], avoid: set[int],
           previous: Candidates | None, dt: float
           ) -> tuple[list[Birth], int, list[int], list[Birth]]:
    S = ctx.settings
    counts: dict[int, int] = {}
    for r in scan.row_receiver[pool].tolist():
        counts[r] = counts.get(r, 0) + 1
    if len(counts) < max(min_rows, dim + 2):
        return [], 0, [], []
    base = _base_anchors(counts, scan.positions, dim, avoid)
    if base is None:
        return [], 0, [], []
    per = [pool[scan.row_receiver[pool] == r] for r in base]
    n_tuples = math.prod(len(p) for p in per)
    if n_tuples > S.birth_max_tuples:
        return [], 0, base, []
    tuples = np.array(list(itertools.product(*per)), int)  # (T, m+2) scan rows
    A = scan.positions[scan.row_receiver[tuples]]
    y, b, ok = _solve(A, scan.rho[tuples], ctx.lik)
    lo, hi = region
    ok &= np.all((y >= lo) & (y <= hi), axis=1)
    ok &= np.abs(b) <= 5.0 * math.sqrt(ctx.prior_var) + 1.0
    if not ok.any():
        return [], n_tuples, base, []
    y, b, tuples = y[ok], b[ok], tuples[ok]
    sd = np.array([_fix_cov(ctx.lik, scan.positions[scan.row_receiver[t]], yy)
                   for t, yy in zip(tuples, y, strict=True)])
    extra = np.minimum(sd[:, :dim, :dim].trace(axis1=1, axis2=2) + sd[:, dim, dim], 25.0)
    best, cost = _verify(ctx, scan, pool, y, b, extra, S.birth_gate)
    n_in = (best >= 0).sum(axis=1)
    keep = np.flatnonzero(n_in >= min_rows)
    keep = keep[np.lexsort((cost[keep], -n_in[keep]))][:S.birth_max_refine]
    # every candidate refined and judged by its evidence (its TOAs as one emission against
    # clutter); the most evident disjoint ones are born
    refined: dict[tuple[int, ...], Birth] = {}
    for j in keep:
        birth = _refine(ctx, scan, pool, best[j][best[j] >= 0], dim, min_rows)
        if birth is not None and birth.log_evidence >= S.birth_min_evidence:
            refined.setdefault(tuple(birth.rows.tolist()), birth)
    births: list[Birth] = []
    taken: set[int] = set()
    for birth in sorted(refined.values(), key=lambda c: -c.log_evidence):
        if taken.intersection(birth.rows.tolist()):
            continue
        if previous is not None and not _recurs(ctx, birth, previous, dt):
            continue
        births.append(birth)
        taken.update(birth.rows.tolist())
    return births, n_tuples, base, list(refined.values())


def _refine(ctx: Context, scan: Scan, pool: np.ndarray, rows: np.ndarray, dim: int,
            min_rows: int) -> Birth | None:
    """The TDOA fix of a candidate's inliers, verified again with its own uncertainty."""
    pos = scan.positions[scan.row_receiver[rows]]
    fix = tdoa_fix(pos, scan.rho[rows])
    if not fix.ok or fix.position is None:
        return None
    y = fix.position
    for _ in range(2):  # the noise's median taken out of the offset
        d = np.linalg.norm(y - pos, axis=1)
        fix = tdoa_fix(pos, scan.rho[rows] - median_error(ctx.lik, d), init=y)
        if not fix.ok or fix.position is None:
            return None
        y = fix.position
    cov = _fix_cov(ctx.lik, pos, y)
    extra = np.array([min(float(np.trace(cov[:dim, :dim]) + cov[dim, dim]), 25.0)])
    best, _ = _verify(ctx, scan, pool, y[None, :], np.array([fix.offset]), extra,
                      ctx.settings.birth_gate)
    inl = np.sort(best[0][best[0] >= 0])
    if len(inl) < min_rows:
        return None
    prior = Prior(y, cov[:dim, :dim], np.zeros(dim))
    log_ev, b = evidence(ctx, scan, prior, inl, anchors_only=True)
    return Birth(y, cov[:dim, :dim], inl, b, log_ev)
