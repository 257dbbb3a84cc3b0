"""One epoch's measurement rows, arranged for the MAP fit.

A row is one TOA as a pseudo-range r = c (toa - ref_e) of emitter e (ref_e: the emitter's
smallest TOA of the epoch), so r = b_e + d + e with b_e the emitter's offset (its prior
mean is c (epoch time - ref_e)), d the distance, e the range error. Anchor rows come per
usable emitter; the phi rows (a mobile's TOA of the target) follow the target's rows and
couple the target's and the mobile's positions. The row structure (which receivers, in
which order) is cached by the builder: it rarely changes between epochs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..epoch import PreparedEpoch
from .state import StateLayout

Link = tuple[str, str]  # (receiver, emitter)


@dataclass(frozen=True, slots=True, eq=False)
class Rows:
    """The rows of one epoch (n rows; the state layout's position slots)."""

    r: np.ndarray  # (n,) pseudo-ranges (m)
    X: np.ndarray  # (n, m) receiver positions of anchor rows (0 for phi rows)
    b_mean: np.ndarray  # (E,) each emitter's offset prior mean
    slot_e: np.ndarray  # (n,) the emitter's position slot
    slot_r: np.ndarray  # (n,) the receiving mobile's slot of a phi row, -1 otherwise
    phi: np.ndarray  # (n,) bool: a phi row
    bcol: np.ndarray  # (n,) fit column of the row's emitter offset
    key: tuple[Link, ...]  # (receiver, emitter) of each row
    emitter: np.ndarray  # (n,) emitter index (0: the target)
    phi_idx: np.ndarray  # indices of the phi rows
    ridx: np.ndarray  # (n, 1) row index, for fancy indexing
    ce: np.ndarray  # (n, m) fit columns of the emitter's position
    cr: np.ndarray  # (n, m) fit columns of a phi row's receiving mobile
    sel: np.ndarray  # (n, slots): +1 emitter slot, -1 receiver slot (phi)

    @classmethod
    def structure(cls, m: int, nslot: int, slot_e: np.ndarray, slot_r: np.ndarray,
                  phi: np.ndarray, bcol: np.ndarray, key: tuple[Link, ...],
                  emitter: np.ndarray) -> Rows:
        """Rows with this structure and no data yet (`with_data` fills it)."""
        n = len(slot_e)
        phi_idx = np.flatnonzero(phi)
        sel = np.zeros((n, nslot))
        sel[np.arange(n), slot_e] = 1.0
        sel[phi_idx, slot_r[phi_idx]] = -1.0
        cols = np.arange(m)[None, :]
        return cls(r=np.zeros(n), X=np.zeros((n, m)), b_mean=np.zeros(nslot), slot_e=slot_e,
                   slot_r=slot_r, phi=phi, bcol=bcol, key=key, emitter=emitter,
                   phi_idx=phi_idx, ridx=np.arange(n)[:, None],
                   ce=slot_e[:, None] * m + cols, cr=np.maximum(slot_r, 0)[:, None] * m + cols,
                   sel=sel)

    def with_data(self, r: np.ndarray, X: np.ndarray, b_mean: np.ndarray) -> Rows:
        """The same structure with this epoch's pseudo-ranges, receiver positions and the
        emitters' offset prior means."""
        return replace(self, r=r, X=X, b_mean=b_mean)

    def take(self, keep: np.ndarray) -> Rows:
        """The rows where `keep` (bool) is set."""
        idx = np.flatnonzero(keep)
        out = Rows.structure(self.X.shape[1], self.sel.shape[1], self.slot_e[idx],
                             self.slot_r[idx], self.phi[idx], self.bcol[idx],
                             tuple(self.key[i] for i in idx), self.emitter[idx])
        return out.with_data(self.r[idx], self.X[idx], self.b_mean)

    def __len__(self) -> int:
        return len(self.r)


class RowBuilder:
    """Builds `Rows` from a prepared epoch for a state layout (caching the structures)."""

    def __init__(self, layout: StateLayout, signal_speed: float, use_phi: bool):
        self.layout = layout
        self.c = float(signal_speed)
        self.use_phi = use_phi
        self._cache: dict[tuple, Rows] = {}

    def build(self, prep: PreparedEpoch, target_tracked: bool) -> Rows:
        """Every usable row: anchors of each usable emitter (the target only when tracked),
        then the phi rows."""
        L, c = self.layout, self.c
        tgt = L.target
        r, X, layout = [], [], []
        b_mean = np.zeros(L.nslot)
        for e_i, e in enumerate(L.emitters):
            er = prep.rows[e]
            if not prep.usable[e] or (e == tgt and not target_tracked):
                continue
            ref = float(er.toa.min())
            ph: tuple[str, ...] = ()
            if e == tgt and self.use_phi and prep.phi:
                ref = min(ref, min(prep.phi.values()))
                ph = tuple(mid for mid in L.mobiles if mid in prep.phi)
            b_mean[e_i] = c * (prep.time - ref)
            r.append(c * (er.toa - ref))
            X.append(er.positions)
            if ph:
                r.append(np.array([c * (prep.phi[mid] - ref) for mid in ph]))
                X.append(np.zeros((len(ph), L.m)))
            layout.append((e_i, er.receivers, ph))
        key = tuple(layout)
        struct = self._cache.get(key)
        if struct is None:
            struct = self._structure(layout)
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = struct
        if not r:
            return struct.with_data(np.zeros(0), np.zeros((0, L.m)), b_mean)
        return struct.with_data(np.concatenate(r), np.concatenate(X), b_mean)

    def _structure(self, layout: list[tuple[int, tuple[str, ...], tuple[str, ...]]]) -> Rows:
        """The structure of `layout` [(emitter index, receivers, phi mobiles)]."""
        L = self.layout
        se: list[int] = []
        sr: list[int] = []
        phi: list[bool] = []
        bcol: list[int] = []
        key: list[Link] = []
        emit: list[int] = []
        for e_i, receivers, ph in layout:
            e = L.emitters[e_i]
            n = len(receivers)
            se += [e_i] * n
            sr += [-1] * n
            phi += [False] * n
            bcol += [L.ns + e_i] * n
            key += [(rid, e) for rid in receivers]
            emit += [e_i] * n
            for mid in ph:
                se.append(0)
                sr.append(1 + L.mobiles.index(mid))
                phi.append(True)
                bcol.append(L.ns)
                key.append((mid, L.target))
                emit.append(0)
        return Rows.structure(L.m, L.nslot, np.array(se, int), np.array(sr, int),
                              np.array(phi, bool), np.array(bcol, int), tuple(key),
                              np.array(emit, int))
