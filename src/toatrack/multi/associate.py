"""Data association of the TOAs that carry no id: which of a receiver's TOAs is each
track's (track-gated, on the exact TOA likelihood with the emission offset integrated out,
toalik.py).

Each pass: for every track, its offset posterior N(b_hat, s_b^2) (first pass: the
assignment-free mixture over all its candidate rows; later passes: from the rows it was
assigned), then every row's normal score under the track's prediction; a row within `gate`
is a candidate pair, costed by its log likelihood ratio against clutter,
log(Pd g / lambda), a missed detection by log(1 - Pd). Per receiver:

* `gnn`: the best joint assignment (scipy.optimize.linear_sum_assignment, one miss column
  per track);
* `jpda`: every feasible joint event of each cluster of tracks sharing candidates,
  enumerated, giving each pair's marginal probability; a track takes its most probable TOA
  when that probability is at least `jpda_min` (hard decisions for the per-track MAP
  updater; its own gates then judge the rows again).

`hypotheses` counts what is evaluated: candidate pairs (gnn) or joint events (jpda), over
all passes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from .settings import BankSettings
from .toalik import logpdf, median_error, offset_posterior
from .tracks import Prior

_BIG = 1e9
_LOG_CAP = 50.0


@dataclass
class Scan:
    """The epoch's anonymous target TOAs, by receiver (anchors, then mobiles at their
    predicted positions)."""

    receivers: list[str]
    positions: np.ndarray  # (R, m)
    pos_cov: np.ndarray  # (R, m, m): zero for anchors
    is_anchor: np.ndarray  # (R,) bool
    row_receiver: np.ndarray  # (n,) receiver index of each row
    rho: np.ndarray  # (n,) c (toa - epoch time), metres
    sample: np.ndarray  # (n,) index of the row's sample in the epoch's data

    def __len__(self) -> int:
        return len(self.rho)


@dataclass
class Association:
    rows: dict[int, np.ndarray]  # track id -> rows assigned (indices into the scan)
    log_evidence: dict[int, float]  # track id -> log p(rows | emitted) / p(rows | clutter)
    unassigned: np.ndarray  # rows assigned to no track
    hypotheses: int = 0
    offsets: dict[int, float] = field(default_factory=dict)  # track id -> b_hat (m)


@dataclass
class Context:
    """What association needs beyond the scan: the noise likelihood and the clutter."""

    lik: Any  # estimators.likelihood's model of the scenario's noise
    pd: float
    density: float  # false TOAs per metre per receiver (other targets' TOAs included)
    prior_var: float  # (c sigma_e)^2, the offset prior
    settings: BankSettings


def _geometry(prior: Prior, scan: Scan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance from each row's receiver to the predicted target, the variance of that
    distance (target and receiver uncertainty along the line of sight), and the unit
    vectors (receiver to target)."""
    diff = prior.position[None, :] - scan.positions[scan.row_receiver]
    d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    u = diff / np.maximum(d, 1e-9)[:, None]
    C = prior.cov[None, :, :] + scan.pos_cov[scan.row_receiver]
    v = np.einsum("ni,nij,nj->n", u, C, u)
    return d, v, u


def _pairs(ctx: Context, scan: Scan, d: np.ndarray, e: np.ndarray, var: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate rows of one track (residual e, predictive variance var beside the
    noise) and their log likelihood ratios against clutter."""
    z = ctx.lik.score(e, d, var)
    cand = np.flatnonzero(np.abs(z) <= ctx.settings.gate)
    ll = math.log(ctx.pd) + logpdf(ctx.lik, e[cand], d[cand], var[cand]) \
        - math.log(ctx.density)
    return cand, np.minimum(ll, _LOG_CAP)


def _conditioned(ctx: Context, scan: Scan, prior: Prior, d: np.ndarray, u: np.ndarray,
                 rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every row's residual and predictive variance given the track's other receivers'
    assigned rows: theta = [offset, position correction] under the linearised TOA model
    with the noise's mean and variance, from the prior and every assigned row but the
    one at the row's own receiver (leave-one-out), so a prediction that is off, or an
    offset that is unknown, is corrected by the other receivers before a receiver's
    TOAs are judged."""
    m = len(prior.position)
    g = np.hstack([np.ones((len(d), 1)), u])  # d rho / d theta
    mu_e = np.asarray(ctx.lik.mean(d), float) * np.ones_like(d)
    s2 = np.asarray(ctx.lik.variance(d), float) * np.ones_like(d) + np.einsum(
        "ni,nij,nj->n", u, scan.pos_cov[scan.row_receiver], u)
    L0 = np.zeros((m + 1, m + 1))
    L0[0, 0] = 1.0 / ctx.prior_var
    L0[1:, 1:] = np.linalg.inv(prior.cov)
    ga = g[rows]
    o = scan.rho[rows] - d[rows] - mu_e[rows]
    w = 1.0 / s2[rows]
    Lam = L0 + (ga * w[:, None]).T @ ga
    eta = (ga * (w * o)[:, None]).sum(axis=0)
    R = len(scan.receivers)
    Lr = np.broadcast_to(Lam, (R, m + 1, m + 1)).copy()
    er = np.broadcast_to(eta, (R, m + 1)).copy()
    recv = scan.row_receiver[rows]
    Lr[recv] -= np.einsum("ni,nj->nij", ga * w[:, None], ga)
    er[recv] -= ga * (w * o)[:, None]
    Sr = np.linalg.inv(Lr)
    th = np.einsum("rij,rj->ri", Sr, er)
    rr = scan.row_receiver
    e = scan.rho - d - (g * th[rr]).sum(axis=1)
    var = np.einsum("ni,nij,nj->n", g, Sr[rr], g) + s2 - np.asarray(
        ctx.lik.variance(d), float) * np.ones_like(d)
    return e, np.maximum(var, 1e-12)


def evidence(ctx: Context, scan: Scan, prior: Prior, rows: np.ndarray,
             anchors_only: bool = False) -> tuple[float, float]:
    """(log likelihood ratio, offset) of `rows` as one track's emission, every receiver of
    the scan that got none of them a missed detection (with `anchors_only`, every anchor:
    a birth is drawn from anchor TOAs only, so a mobile without one of its rows is no
    evidence against it)."""
    group = scan.row_receiver[rows]
    n_recv = len(scan.receivers)
    if anchors_only:
        index = np.cumsum(scan.is_anchor) - 1  # receiver -> anchor number
        group, n_recv = index[group], int(scan.is_anchor.sum())
    if len(rows) == 0:
        return n_recv * math.log1p(-ctx.pd) if ctx.pd < 1 else -_LOG_CAP, 0.0
    d, v, _ = _geometry(prior, scan)
    post = offset_posterior(ctx.lik, scan.rho[rows] - d[rows], d[rows], v[rows],
                            group, n_recv, ctx.pd, ctx.density, ctx.prior_var)
    assert post is not None
    return post.log_evidence, post.b


def associate(ctx: Context, scan: Scan, priors: dict[int, Prior]) -> Association:
    """Assign the scan's rows to the tracks of `priors` (module docstring)."""
    S = ctx.settings
    ids = list(priors)
    n = len(scan)
    hyp = 0
    geo = {t: _geometry(priors[t], scan) for t in ids}
    assigned: dict[int, np.ndarray] = {t: np.zeros(0, int) for t in ids}
    offsets: dict[int, float] = {}
    for p in range(S.offset_passes):
        cands: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for t in ids:
            d, v, u = geo[t]
            if p == 0 or len(assigned[t]) < 2:  # the assignment-free offset mixture
                post = _offset(ctx, scan, d, v)
                if post is None:
                    continue
                offsets[t] = post[0]
                e, var = scan.rho - post[0] - d, v + post[1]
            else:  # leave-one-out on the assigned rows
                e, var = _conditioned(ctx, scan, priors[t], d, u, assigned[t])
            cands[t] = _pairs(ctx, scan, d, e, var)
        rows, h = _assign(ctx, scan, cands, S.associator)
        hyp += h
        assigned = {t: rows.get(t, np.zeros(0, int)) for t in ids}
    used = np.zeros(n, bool)
    for r in assigned.values():
        used[r] = True
    if S.ambiguity < 1.0:
        assigned = {t: _unambiguous(scan, assigned[t], cands.get(t), S.ambiguity,
                                    S.keep_rows) for t in ids}
    if S.evidence == "mixture":
        log_ev = {t: _mixture_evidence(ctx, scan, cands.get(t)) for t in ids}
    else:
        log_ev = {t: evidence(ctx, scan, priors[t], assigned[t])[0] for t in ids}
    return Association(assigned, log_ev, np.flatnonzero(~used), hyp, offsets)


def _mixture_evidence(ctx: Context, scan: Scan, cand: tuple[np.ndarray, np.ndarray] | None
                      ) -> float:
    """log p(rows | the track emitted) / p(rows | clutter) over its candidates, each
    receiver a mixture (missed, or one of its candidates): the IPDA evidence, which does
    not count a TOA the assignment gave to another track, or left out, as a miss."""
    miss = math.log1p(-ctx.pd) if ctx.pd < 1 else -_LOG_CAP
    R = len(scan.receivers)
    if cand is None or len(cand[0]) == 0:
        return R * miss
    rows, ll = cand
    per = np.zeros(R)
    np.add.at(per, scan.row_receiver[rows], np.exp(ll))
    return float(np.log(math.exp(miss) + per).sum())


def _unambiguous(scan: Scan, rows: np.ndarray,
                 cand: tuple[np.ndarray, np.ndarray] | None, ratio: float,
                 keep: int) -> np.ndarray:
    """The track's rows without those whose receiver has another candidate at least
    `ratio` as likely (most ambiguous first), while more than `keep` remain: one wrong TOA
    biases the track more than one TOA fewer costs it."""
    if cand is None or len(rows) <= keep:
        return rows
    cr, ll = cand
    score = dict(zip(cr.tolist(), ll.tolist(), strict=True))
    recv = scan.row_receiver
    amb: list[tuple[float, int]] = []
    for r in rows.tolist():
        others = [w for c, w in score.items() if recv[c] == recv[r] and c != r]
        if others and r in score:
            q = math.exp(min(max(others) - score[r], _LOG_CAP))
            if q >= ratio:
                amb.append((q, r))
    drop = {r for _, r in sorted(amb, reverse=True)[:max(0, len(rows) - keep)]}
    return np.array([r for r in rows.tolist() if r not in drop], int)


def _offset(ctx: Context, scan: Scan, d: np.ndarray, v: np.ndarray
            ) -> tuple[float, float] | None:
    """N(b_hat, s_b^2) of one track from every plausible anchor row (toalik step 1)."""
    beta = scan.rho - d
    noise = np.asarray(ctx.lik.variance(d), float) + v
    reach = 4.0 * math.sqrt(ctx.prior_var) + ctx.settings.gate * np.sqrt(noise)
    rows = np.flatnonzero(scan.is_anchor[scan.row_receiver]
                          & (np.abs(beta - median_error(ctx.lik, d)) <= reach))
    if len(rows) == 0:
        return None
    post = offset_posterior(ctx.lik, beta[rows], d[rows], v[rows], scan.row_receiver[rows],
                            len(scan.receivers), ctx.pd, ctx.density, ctx.prior_var)
    return None if post is None else (post.b, post.var)


def _assign(ctx: Context, scan: Scan, cands: dict[int, tuple[np.ndarray, np.ndarray]],
            how: str) -> tuple[dict[int, np.ndarray], int]:
    """Per receiver, GNN or JPDA over the candidate pairs; (track -> rows, hypotheses)."""
    miss = math.log1p(-ctx.pd) if ctx.pd < 1 else -_LOG_CAP
    by_recv: dict[int, list[tuple[int, int, float]]] = {}
    for t, (rows, ll) in cands.items():
        for r, w in zip(rows.tolist(), ll.tolist(), strict=True):
            by_recv.setdefault(int(scan.row_receiver[r]), []).append((t, r, w))
    out: dict[int, list[int]] = {}
    hyp = 0
    for pairs in by_recv.values():
        if how == "jpda":
            chosen, h = _jpda(pairs, miss, ctx.settings)
        else:
            chosen, h = _gnn(pairs, miss)
        hyp += h
        for t, r in chosen:
            out.setdefault(t, []).append(r)
    return {t: np.array(sorted(r), int) for t, r in out.items()}, hyp


def _gnn(pairs: list[tuple[int, int, float]], miss: float) -> tuple[list[tuple[int, int]], int]:
    tracks = sorted({t for t, _, _ in pairs})
    rows = sorted({r for _, r, _ in pairs})
    ti = {t: i for i, t in enumerate(tracks)}
    ri = {r: i for i, r in enumerate(rows)}
    nt = len(tracks)
    C = np.full((nt, len(rows) + nt), _BIG)
    for t, r, w in pairs:
        C[ti[t], ri[r]] = -w
    C[np.arange(nt), len(rows) + np.arange(nt)] = -miss
    a, b = linear_sum_assignment(C)
    out = [(tracks[i], rows[j]) for i, j in zip(a, b, strict=True)
           if j < len(rows) and C[i, j] < _BIG]
    return out, len(pairs)


def _clusters(pairs: list[tuple[int, int, float]]) -> list[list[tuple[int, int, float]]]:
    """Connected components of the track-row candidate graph."""
    parent: dict[tuple[str, int], tuple[str, int]] = {}

    def find(x: tuple[str, int]) -> tuple[str, int]:
        while parent.setdefault(x, x) != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for t, r, _ in pairs:
        a, b = find(("t", t)), find(("r", r))
        if a != b:
            parent[a] = b
    groups: dict[tuple[str, int], list[tuple[int, int, float]]] = {}
    for p in pairs:
        groups.setdefault(find(("t", p[0])), []).append(p)
    return list(groups.values())


def _jpda(pairs: list[tuple[int, int, float]], miss: float, S: BankSettings
          ) -> tuple[list[tuple[int, int]], int]:
    out: list[tuple[int, int]] = []
    hyp = 0
    for cl in _clusters(pairs):
        tracks = sorted({t for t, _, _ in cl})
        opts: dict[int, list[tuple[int, float]]] = {t: [] for t in tracks}
        for t, r, w in cl:
            opts[t].append((r, w))
        n_events = math.prod(len(o) + 1 for o in opts.values())
        if n_events > S.jpda_max_events:
            chosen, h = _gnn(cl, miss)
            out += chosen
            hyp += h
            continue
        events, weights = _enumerate(tracks, opts, miss)
        hyp += len(events)
        w = np.exp(np.array(weights) - max(weights))
        w /= w.sum()
        beta: dict[tuple[int, int], float] = {}
        for ev, p in zip(events, w.tolist(), strict=True):
            for t, r in ev:
                beta[(t, r)] = beta.get((t, r), 0.0) + p
        for t in tracks:
            best = max(((beta.get((t, r), 0.0), r) for r, _ in opts[t]), default=(0.0, -1))
            if best[0] >= S.jpda_min:
                out.append((t, best[1]))
    return out, hyp


def _enumerate(tracks: list[int], opts: dict[int, list[tuple[int, float]]], miss: float
               ) -> tuple[list[list[tuple[int, int]]], list[float]]:
    """Every joint event (each track missed or on a distinct row) and its log weight."""
    events: list[list[tuple[int, int]]] = []
    weights: list[float] = []

    def rec(i: int, used: frozenset, ev: list[tuple[int, int]], w: float) -> None:
        if i == len(tracks):
            events.append(list(ev))
            weights.append(w)
            return
        t = tracks[i]
        rec(i + 1, used, ev, w + miss)
        for r, lw in opts[t]:
            if r not in used:
                ev.append((t, r))
                rec(i + 1, used | {r}, ev, w + lw)
                ev.pop()

    rec(0, frozenset(), [], 0.0)
    return events, weights
