"""The MAP tracker's Gaussian state and its motion model.

State [y, z_1 .. z_M, v]: the target's position, every mobile's position (contiguous
position slots: target first), then the target's velocity. The fit's unknowns are the
state and one emission offset per emitter (columns ns .. ns + E - 1).

Motion: the target a constant-velocity model (process noise PSD q); each mobile moves as
commanded, z' = z + dT cap(u), with a small random walk around it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..kalman import cv_model


@dataclass(frozen=True)
class StateLayout:
    """Where each part of the state sits."""

    m: int  # position dimension
    target: str
    mobiles: tuple[str, ...]

    @property
    def nslot(self) -> int:
        """Position slots: the target, then the mobiles."""
        return 1 + len(self.mobiles)

    @property
    def vc(self) -> int:
        """First column of the target's velocity."""
        return self.m * self.nslot

    @property
    def ns(self) -> int:
        """State size."""
        return self.m * self.nslot + self.m

    @property
    def emitters(self) -> tuple[str, ...]:
        return (self.target, *self.mobiles)

    @property
    def nv(self) -> int:
        """Fit unknowns: the state and one offset per emitter."""
        return self.ns + self.nslot

    def slot(self, k: int) -> slice:
        """Columns of position slot k (0: the target, 1 + i: mobile i)."""
        return slice(k * self.m, (k + 1) * self.m)

    @property
    def velocity(self) -> slice:
        return slice(self.vc, self.vc + self.m)

    @property
    def target_block(self) -> np.ndarray:
        """Indices of the target's position and velocity."""
        return np.r_[0:self.m, self.vc:self.vc + self.m]


@dataclass
class FilterState:
    """The Gaussian N(x, P) of the state and whether the target is tracked yet."""

    layout: StateLayout
    x: np.ndarray
    P: np.ndarray
    has_target: bool = False
    _cv: dict[tuple[float, float], tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, repr=False)

    @classmethod
    def initial(cls, layout: StateLayout, mobile_starts: dict[str, np.ndarray],
                mobile_std: float) -> FilterState:
        """No target yet; every mobile at its known deployment position (std given)."""
        m = layout.m
        x = np.zeros(layout.ns)
        P = np.eye(layout.ns)
        for k, mid in enumerate(layout.mobiles):
            s = layout.slot(k + 1)
            x[s] = mobile_starts[mid]
            P[s, s] = mobile_std ** 2 * np.eye(m)
        return cls(layout, x, P)

    def copy(self) -> FilterState:
        return FilterState(self.layout, self.x.copy(), self.P.copy(), self.has_target,
                           self._cv)

    def predict(self, dT: float, q: float, commands: dict[str, np.ndarray],
                mobile_q: float) -> None:
        """One epoch of the motion model (nothing on a first epoch: dT <= 0)."""
        if dT <= 0.0:
            return
        L = self.layout
        m, vc = L.m, L.vc
        F = np.eye(L.ns)
        Q = np.zeros((L.ns, L.ns))
        if self.has_target:
            key = (dT, float(q))
            if key not in self._cv:
                self._cv.clear()
                self._cv[key] = cv_model(m, dT, key[1])
            g, qm = self._cv[key]
            idx = L.target_block
            F[np.ix_(idx, idx)] = g
            Q[np.ix_(idx, idx)] = qm
        for k, mid in enumerate(L.mobiles):
            s = L.slot(k + 1)
            self.x[s] += dT * commands.get(mid, np.zeros(m))
            Q[s, s] = mobile_q * dT * np.eye(m)
        self.x[:m] += dT * self.x[vc:vc + m]
        P = F @ self.P @ F.T + Q
        self.P = 0.5 * (P + P.T)

    def start_target(self, y0: np.ndarray, std: float, v0: np.ndarray | None,
                     velocity_std: float) -> None:
        """A new target track at y0 (std), velocity v0 or 0, uncorrelated with the
        mobiles."""
        L = self.layout
        m = L.m
        self.x[:m] = y0
        self.x[L.velocity] = 0.0 if v0 is None else v0
        for sl in (slice(0, m), L.velocity):
            self.P[sl, :] = 0.0
            self.P[:, sl] = 0.0
        self.P[:m, :m] = std ** 2 * np.eye(m)
        self.P[L.velocity, L.velocity] = velocity_std ** 2 * np.eye(m)
        self.has_target = True

    @property
    def position(self) -> np.ndarray:
        return self.x[:self.layout.m]

    @property
    def velocity(self) -> np.ndarray:
        return self.x[self.layout.velocity]

    def mobile(self, k: int) -> np.ndarray:
        return self.x[self.layout.slot(k + 1)]

    def mobile_cov(self, k: int) -> np.ndarray:
        s = self.layout.slot(k + 1)
        return self.P[s, s]

    def mobiles(self) -> dict[str, np.ndarray]:
        return {mid: self.mobile(k).copy() for k, mid in enumerate(self.layout.mobiles)}
