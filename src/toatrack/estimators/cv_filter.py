"""The constant-velocity Kalman filter of the baseline (its step 2 and 3): the model
matrices G, Q (also the PCRB's dynamics and the multi-target tracks'), the filter, and
how a TDOA fix feeds it."""

from __future__ import annotations

import numpy as np

from .tdoa_fix import TdoaFix


def cv_model(dim: int, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    """(G, Q) of the constant-velocity model, state [pos (dim), vel (dim)]."""
    eye = np.eye(dim)
    g = np.block([[eye, dt * eye], [np.zeros((dim, dim)), eye]])
    qm = q * np.block([[dt**3 / 3.0 * eye, dt**2 / 2.0 * eye], [dt**2 / 2.0 * eye, dt * eye]])
    return g, qm


class ConstantVelocityKF:
    """Kalman filter on [pos, vel] with position measurements (H = [I 0])."""

    def __init__(self, dim: int, q: float):
        self.dim = dim
        self.q = float(q)
        self.x = np.zeros(2 * dim)  # [pos, vel]; meaningful once initialised
        self.P = np.zeros((2 * dim, 2 * dim))
        self.initialised = False

    def initialise(self, position: np.ndarray, pos_cov: np.ndarray,
                   velocity: np.ndarray | None = None, vel_var: float = 1.0) -> None:
        m = self.dim
        self.x = np.concatenate([np.asarray(position, float),
                                 np.zeros(m) if velocity is None else np.asarray(velocity, float)])
        self.P = np.zeros((2 * m, 2 * m))
        self.P[:m, :m] = pos_cov
        self.P[m:, m:] = vel_var * np.eye(m)
        self.initialised = True

    def predict(self, dt: float, control: np.ndarray | None = None) -> None:
        """CV prediction; with `control` (commanded velocity, known input) the velocity is
        replaced by it: pos' = pos + dt u, vel' = u."""
        if dt <= 0.0:
            return
        m = self.dim
        g, qm = cv_model(m, dt, self.q)
        if control is None:
            self.x = g @ self.x
            self.P = g @ self.P @ g.T + qm
        else:
            u = np.asarray(control, dtype=float)
            gu = np.zeros_like(g)
            gu[:m, :m] = np.eye(m)
            self.x = np.concatenate([self.x[:m] + dt * u, u])
            self.P = gu @ self.P @ gu.T + qm
        self.P = 0.5 * (self.P + self.P.T)

    def update(self, z: np.ndarray, r: np.ndarray) -> None:
        """Position measurement z with covariance r (Joseph form)."""
        m = self.dim
        h = np.hstack([np.eye(m), np.zeros((m, m))])
        s = h @ self.P @ h.T + r
        k = np.linalg.solve(s, h @ self.P).T
        self.x = self.x + k @ (np.asarray(z, float) - self.x[:m])
        ikh = np.eye(2 * m) - k @ h
        self.P = ikh @ self.P @ ikh.T + k @ r @ k.T
        self.P = 0.5 * (self.P + self.P.T)


# --------------------------------------------------------------------------- tracker


def _absorb(flt: ConstantVelocityKF, fix: TdoaFix, vel_var: float) -> None:
    """A good fix updates the filter, or starts it (velocity variance vel_var)."""
    if fix.position is None or fix.covariance is None:
        return
    if flt.initialised:
        flt.update(fix.position, fix.covariance)
    else:
        flt.initialise(fix.position, fix.covariance, vel_var=vel_var)
