"""Pursuers assigned to targets: M mobiles to K tracks each epoch, and their commands.

`assign` (the policy): every (mobile i, track j) pair is costed by

    cost_ij = tau_ij / dT  -  info_weight * gain_ij  -  hysteresis [j was i's last epoch]

with tau_ij the intercept time (navigation.meeting_time: full speed, the track's
constant-velocity prediction; capped at intercept_horizon) and gain_ij the share of the
track's position covariance trace that one TOA of the pursuer removes, the pursuer where it
will be after this epoch's move towards the meeting point: with P the track's covariance,
u the line of sight and a = 1 / var(d) the TOA's information about the range at that
distance (the Fisher information of a Gaussian of the noise model's variance: a lower
bound on the exact one), (P^-1 + a u u')^-1 = P - a P u u' P / (1 + a u' P u), so
gain_ij = a |P u|^2 / ((1 + a u' P u) tr P). Solved by linear_sum_assignment; the mobiles
left over (M > K) take their cheapest track. Captured tracks (estimated range within the
capture radius) leave the problem while any is uncaptured, so a pursuer that caught its
target turns to another.

`nearest` (the baseline): each mobile chases the nearest uncaptured track (by estimate).

Each track has its own navigator (the scenario's law, its own velocity smoother), handed
the track's estimate with the mobiles assigned to it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..model import VelocityCommand
from ..navigation import CubicNavigator, navigator_for_scenario
from ..scenario import Scenario
from .tracks import MultiEstimate, TrackEstimate


@dataclass(frozen=True)
class PursuitSettings:
    info_weight: float = 10.0  # epochs of intercept time worth the whole covariance trace
    hysteresis: float = 2.0  # epochs of cost an unchanged pair saves


def _meeting_times(rel: np.ndarray, v: np.ndarray, speed: np.ndarray, radius: float,
                   horizon: float) -> np.ndarray:
    """navigation.meeting_time over (M, K) pairs at once (horizon where never)."""
    c = (rel * rel).sum(axis=2) - radius ** 2
    a = (v * v).sum(axis=2) - speed[:, None] ** 2
    b = 2.0 * ((rel * v).sum(axis=2) - speed[:, None] * radius)
    with np.errstate(all="ignore"):
        disc = b * b - 4.0 * a * c
        sq = np.sqrt(np.maximum(disc, 0.0))
        r1 = (-b - sq) / (2.0 * a)
        r2 = (-b + sq) / (2.0 * a)
        lin = np.where(b < 0, -c / b, np.inf)
    r1 = np.where(r1 >= 0, r1, np.inf)
    r2 = np.where(r2 >= 0, r2, np.inf)
    tau = np.where(np.abs(a) < 1e-12, lin, np.where(disc >= 0, np.minimum(r1, r2), np.inf))
    tau = np.where(c <= 0, 0.0, tau)
    return np.minimum(np.nan_to_num(tau, nan=horizon, posinf=horizon), horizon)


class Pursuit:
    """Assigns mobiles to confirmed tracks each epoch and issues their commands."""

    def __init__(self, sc: Scenario, policy: str = "assign",
                 settings: PursuitSettings | None = None):
        if policy not in ("assign", "nearest"):
            raise ValueError(f"pursuit policy must be assign or nearest, not {policy!r}")
        self.sc = sc
        self.policy = policy
        self.settings = settings or PursuitSettings()
        self.nav = sc.navigation
        self.dt = sc.epoch_interval
        self.mids = list(sc.mobile_ids)
        self.speed = np.array([m.max_speed for m in sc.mobiles], float)
        from ..estimators.likelihood import likelihood_for

        self.lik = likelihood_for(sc.noise)
        self.reset()

    def reset(self) -> None:
        self.navigators: dict[int, CubicNavigator] = {}
        self.assignment: dict[str, int] = {}
        self.captured: set[int] = set()

    # ------------------------------------------------------------------ policy

    def costs(self, z: np.ndarray, tracks: list[TrackEstimate]) -> np.ndarray:
        """(M, K) costs of the assign policy (module docstring), vectorised."""
        S, dt = self.settings, self.dt
        y = np.array([t.estimate.position for t in tracks], float)
        v = np.array([t.estimate.velocity for t in tracks], float)
        P = np.array([t.estimate.position_cov if t.estimate.position_cov is not None
                      else np.eye(len(y[0])) for t in tracks], float)
        rel = y[None, :, :] - z[:, None, :]
        vv = np.broadcast_to(v[None, :, :], rel.shape)
        tau = _meeting_times(rel, vv, self.speed, self.nav.capture_radius,
                             self.nav.intercept_horizon)
        meet = rel + tau[:, :, None] * vv
        nm = np.linalg.norm(meet, axis=2, keepdims=True)
        step = np.minimum(self.speed[:, None, None] * dt, nm)
        z1 = z[:, None, :] + step * meet / np.maximum(nm, 1e-9)
        los = (y + dt * v)[None, :, :] - z1
        d = np.linalg.norm(los, axis=2)
        u = los / np.maximum(d, 1e-9)[:, :, None]
        a = 1.0 / np.asarray(self.lik.variance(d), float)
        Pu = np.einsum("kij,mkj->mki", P, u)
        uPu = (u * Pu).sum(axis=2)
        gain = a * (Pu * Pu).sum(axis=2) / ((1.0 + a * uPu) * np.trace(P, axis1=1, axis2=2))
        cost = tau / dt - S.info_weight * gain
        for i, k in enumerate(self.mids):
            j = self.assignment.get(k)
            for c, t in enumerate(tracks):
                if t.track == j:
                    cost[i, c] -= S.hysteresis
        return cost

    def assign(self, z: np.ndarray, tracks: list[TrackEstimate]) -> dict[str, int]:
        """mobile -> track id (the policy's choice this epoch)."""
        if not tracks or not self.mids:
            return {}
        if len(tracks) == 1:
            return {k: tracks[0].track for k in self.mids}
        if self.policy == "nearest":
            y = np.array([t.estimate.position for t in tracks], float)
            j = np.argmin(np.linalg.norm(z[:, None, :] - y[None, :, :], axis=2), axis=1)
            return {k: tracks[int(j[i])].track for i, k in enumerate(self.mids)}
        cost = self.costs(z, tracks)
        rows, cols = linear_sum_assignment(cost)
        out = {self.mids[i]: tracks[c].track for i, c in zip(rows, cols, strict=True)}
        for i, k in enumerate(self.mids):
            if k not in out:
                out[k] = tracks[int(np.argmin(cost[i]))].track
        return out

    # ------------------------------------------------------------------ commands

    def commands(self, est: MultiEstimate) -> tuple[dict[str, VelocityCommand], dict[str, int]]:
        """This epoch's commands and assignment (no confirmed track: no command)."""
        confirmed = [t for t in est.confirmed if np.all(np.isfinite(t.estimate.position))]
        if not confirmed or not self.mids:
            return {}, {}
        z = np.array([est.mobiles[k] for k in self.mids], float)
        for t in confirmed:
            if float(np.min(np.linalg.norm(z - t.estimate.position, axis=1))) \
                    <= self.nav.capture_radius:
                self.captured.add(t.track)
        open_ = [t for t in confirmed if t.track not in self.captured] or confirmed
        assignment = self.assign(z, open_)
        self.assignment = dict(assignment)
        by_track: dict[int, list[str]] = {}
        for k, j in assignment.items():
            by_track.setdefault(j, []).append(k)
        cmds: dict[str, VelocityCommand] = {}
        for t in confirmed:
            ks = by_track.get(t.track)
            if not ks:
                continue
            nav = self.navigators.get(t.track)
            if nav is None:
                nav = self.navigators[t.track] = navigator_for_scenario(self.sc)
            sub = dataclasses.replace(t.estimate, mobiles={k: est.mobiles[k] for k in ks})
            cmds.update(nav.commands(sub))
        return cmds, assignment


@dataclass
class CaptureLog:
    """Truth-side bookkeeping of a pursuit run: first capture epoch of every target."""

    radius: float
    first: dict[str, int] = field(default_factory=dict)

    def add(self, epoch: int, targets: dict[str, np.ndarray],
            mobiles: dict[str, np.ndarray]) -> None:
        for tid, y in targets.items():
            if tid in self.first or not mobiles:
                continue
            r = min(float(np.linalg.norm(z - y)) for z in mobiles.values())
            if r <= self.radius:
                self.first[tid] = epoch

    def all_captured(self, targets: list[str]) -> int | None:
        if not targets or any(t not in self.first for t in targets):
            return None
        return max(self.first[t] for t in targets)


