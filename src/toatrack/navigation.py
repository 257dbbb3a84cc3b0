"""Mobile sensor navigation: the cubic law, eq. (8), in capture and keep-distance modes, and
an intercept law for capture at the physical limit (reachability.py).

Geometry (eqs. 4-7): LOS angle sigma = atan2(y2 - z2, y1 - z1), range r = |y - z|,
target speed nu and heading theta, sensor speed mu and heading psi.

    capture        psi = sigma + K delta^3,  mu = top speed                   (8)
    keep-distance  psi = sigma + K delta^3,  mu = nu cos(theta - sigma) / cos(K delta^3)  (10)

delta (the paper's Fig. 2 is lost, NOTES.md) has two readings, both implemented:
    "los-rotation"      delta = sigma_j - sigma_ref, the LOS rotation since the first
                        command (a cubic form of parallel navigation);
    "heading-relative"  delta = theta_j - sigma_j, the target heading relative to the LOS.

The law is continuous-time; this is a discrete controller that issues one velocity per
epoch, so it adds these safeguards (each a scenario field, all documented in the README):
  1. lead clamp: |K delta^3| <= max_lead (< pi/2), so the commanded heading never points
     away from the target and cos(K delta^3) in (10) never vanishes;
  2. top speed: every command is capped at the sensor's max_speed;
  3. no overshoot (capture): when the predicted target position y + dT v is reachable
     within one epoch, the command lands exactly on it; after capture this makes the
     sensor follow the target instead of circling it;
  4. range correction (keep-distance): (10) only holds r' = 0 and never corrects an
     initial range error, so r' = -g (r - d) is demanded instead, with g dT capped at 1
     (g = range_gain; g = 0 is the paper's law exactly). A negative mu means "back off":
     the velocity points along psi + pi;
  5. 3-D: the law acts in the horizontal plane; the vertical channel closes the height
     difference within the speed budget;
  6. no estimate, no command: an estimate with a non-finite target or mobile position
     (e.g. the Kalman baseline before its first fix) yields no command for that mobile,
     which then holds its last velocity (what a mobile does when a command is late).

The intercept law (navigation.law = "intercept", capture mode only) heads at full speed
for the meeting point: under the estimate's constant-velocity prediction y + v tau, the
first tau with |y + v tau - z| = mu tau + r_aim, where r_aim is the capture radius less
`intercept_sigmas` standard deviations of the position estimate along the line of sight
(its covariance, when the tracker gives one). On the true trajectory this is the straight
line of the physical limit; re-planned every epoch it follows a curving target. It keeps
safeguards 2, 3 (landing on y + dT v, then following) and 6; 3-D is native (the meeting
point is a 3-D point). The meeting point is tau (~25 s) ahead, so its error is tau times
the velocity's: the law runs on the tracker's velocity through a filter whose gain adapts
to how noisy that velocity is (VelocitySmoother: WMMA's finite difference, 0.56 m/s RMS
error on Example 1, is averaged over many epochs, the Kalman's, 0.19 m/s, over a few.
Median capture epoch, unfiltered -> filtered: WMMA 36 -> 28 on Example 1 (10 paired
runs); the Kalman 27 -> 29 on Example 1 but 29 -> 27 on hall3d (20); the map tracker
25 -> 24 on hall3d, the same in Example 1 and 4-case2 (10). intercept_accel = 1000
leaves the velocity unfiltered. A
missing velocity means a target at rest (pure pursuit); a target that the sensor cannot
catch under the prediction is chased towards y + v H (H = intercept_horizon, also the cap
on tau).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import ArrayLike

from .model import Estimate, VelocityCommand
from .scenario import NavigationSpec, Scenario
from .world import cap_speed


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    return float(math.atan2(math.sin(a), math.cos(a)))


def position_cov(cov: ArrayLike | None, dim: int) -> np.ndarray | None:
    """The estimate's target covariance if it is a usable (dim, dim) symmetric PSD matrix,
    else None: a malformed covariance must not stop the sensor."""
    if cov is None:
        return None
    c = np.asarray(cov, dtype=float)
    if c.shape != (dim, dim) or not np.all(np.isfinite(c)):
        return None
    c = 0.5 * (c + c.T)
    if float(np.linalg.eigvalsh(c).min()) < -1e-9 * max(1.0, float(np.abs(c).max())):
        return None
    return c


def meeting_time(rel: np.ndarray, v: np.ndarray, speed: float, radius: float) -> float | None:
    """First tau >= 0 with |rel + v tau| = speed tau + radius (rel = target - sensor, the
    target moving at v): when a sensor at full speed can first be within `radius` of it.
    0 if it already is; None if it never can (a target at least as fast, moving away)."""
    c = float(rel @ rel) - radius**2
    if c <= 0:
        return 0.0
    a = float(v @ v) - speed**2
    b = 2.0 * (float(rel @ v) - speed * radius)
    if abs(a) < 1e-12:  # equal speeds: the equation is linear
        return -c / b if b < 0 else None
    disc = b * b - 4.0 * a * c
    if disc < 0:
        return None
    sq = math.sqrt(disc)
    # the roots, written without cancellation; the smallest non-negative one counts
    q = -0.5 * (b + math.copysign(sq, b))
    roots = sorted(r for r in (q / a, c / q if q != 0 else math.inf) if r >= 0)
    return roots[0] if roots else None


class CubicNavigator:
    """Turns each estimate into a velocity command per mobile sensor (never reads truth)."""

    law = "cubic"

    def __init__(self, spec: NavigationSpec, epoch_interval: float,
                 max_speeds: dict[str, float]) -> None:
        self.spec = spec
        self.dt = float(epoch_interval)
        self.max_speeds = dict(max_speeds)
        self._sigma_ref: dict[str, float] = {}

    @classmethod
    def for_scenario(cls, sc: Scenario) -> CubicNavigator:
        return cls(sc.navigation, sc.epoch_interval,
                   {k: m.max_speed for k, m in zip(sc.mobile_ids, sc.mobiles, strict=True)})

    def reset(self) -> None:
        self._sigma_ref.clear()

    def commands(self, estimate: Estimate) -> dict[str, VelocityCommand]:
        """One command per mobile sensor of the estimate (none where it is not finite)."""
        y = np.asarray(estimate.position, dtype=float)
        v = np.asarray(estimate.velocity, dtype=float)
        if not np.all(np.isfinite(y)):
            return {}
        if not np.all(np.isfinite(v)):
            v = np.zeros_like(y)
        cov = position_cov(estimate.position_cov, len(y))
        out = {}
        for k, z in estimate.mobiles.items():
            z = np.asarray(z, dtype=float)
            if k in self.max_speeds and np.all(np.isfinite(z)):
                out[k] = self.command(k, y, v, z, cov)
        return out

    def lead_angle(self, mobile: str, sigma: float, theta: float) -> float:
        """K delta^3, clamped to +-max_lead."""
        s = self.spec
        if s.delta == "los-rotation":
            ref = self._sigma_ref.setdefault(mobile, sigma)
            delta = wrap_angle(sigma - ref)
        else:
            delta = wrap_angle(theta - sigma)
        lead = s.K * delta**3
        return float(np.clip(lead, -s.max_lead, s.max_lead))

    def command(self, mobile: str, y: np.ndarray, v: np.ndarray, z: np.ndarray,
                cov: np.ndarray | None = None) -> VelocityCommand:
        """The cubic law's command (the covariance is not used)."""
        s, dt = self.spec, self.dt
        mu_max = self.max_speeds[mobile]
        rel = y - z
        r = float(np.linalg.norm(rel))
        sigma = math.atan2(rel[1], rel[0])
        nu = float(np.linalg.norm(v[:2]))
        theta = math.atan2(v[1], v[0]) if nu > 0 else sigma
        lead = self.lead_angle(mobile, sigma, theta)
        psi = sigma + lead
        heading = np.zeros_like(z)
        heading[0], heading[1] = math.cos(psi), math.sin(psi)
        vertical = np.zeros_like(z)
        if len(z) == 3:  # safeguard 5
            vertical[2] = float(np.clip((y[2] + dt * v[2] - z[2]) / dt, -mu_max, mu_max))
        budget = math.sqrt(max(mu_max**2 - float(vertical @ vertical), 0.0))

        if s.mode == "capture":
            aim = y + dt * v - z  # where the target will be after this epoch
            if float(np.linalg.norm(aim)) <= mu_max * dt:
                velocity = aim / dt  # safeguard 3: land on it, then follow
            else:
                velocity = budget * heading + vertical
        else:
            radial = nu * math.cos(theta - sigma)
            correction = min(s.range_gain, 1.0 / dt) * (r - s.distance)
            mu = (radial + correction) / math.cos(lead)
            mu = float(np.clip(mu, -budget, budget))
            velocity = mu * heading + vertical
        velocity = cap_speed(velocity, mu_max)
        return VelocityCommand(mobile=mobile, velocity=velocity, mode=s.mode,
                               range_estimate=r)


class VelocitySmoother:
    """A steady-state Kalman filter on the tracker's target velocity, random-walk model:
    process noise (accel dT)^2 per axis, measurement noise estimated online from the
    epoch-to-epoch changes of the velocity (var(v_j - v_{j-1}) ~ 2 sigma_v^2 for a
    target that turns slowly). The gain falls as that noise grows against accel dT: a
    noisy finite-difference velocity (WMMA's) is averaged over many epochs, a filtered
    one (Kalman's) over a few; the meeting point, tau seconds ahead, needs it: its error
    is tau times the velocity's. On exact velocities it changes nothing measurable."""

    def __init__(self, accel: float, dt: float, memory: float = 0.1) -> None:
        self.q = (accel * dt) ** 2
        self.memory = memory
        self.reset()

    def reset(self) -> None:
        self.v: np.ndarray | None = None  # the smoothed velocity
        self.last: np.ndarray | None = None  # the last raw velocity
        self.change2: float | None = None  # EMA of |v_j - v_{j-1}|^2 per axis

    def gain(self) -> float:
        if self.change2 is None:
            return 1.0
        r = 0.5 * self.change2  # sigma_v^2 per axis
        if r <= 0:
            return 1.0
        prior = 0.5 * (self.q + math.sqrt(self.q**2 + 4.0 * self.q * r))
        return prior / (prior + r)

    def update(self, v: np.ndarray) -> np.ndarray:
        """The smoothed velocity after the tracker's new one (a non-finite one is skipped)."""
        if not np.all(np.isfinite(v)):
            return self.v.copy() if self.v is not None else np.full_like(v, np.nan)
        if self.v is None or self.v.shape != v.shape:
            self.v, self.last = v.copy(), v.copy()
            return self.v.copy()
        d2 = float(np.sum((v - self.last) ** 2)) / len(v)
        self.change2 = d2 if self.change2 is None else (
            (1.0 - self.memory) * self.change2 + self.memory * d2)
        self.last = v.copy()
        self.v = self.v + self.gain() * (v - self.v)
        return self.v.copy()


class InterceptNavigator(CubicNavigator):
    """Capture at the physical limit: full speed towards the predicted meeting point."""

    law = "intercept"

    def __init__(self, spec: NavigationSpec, epoch_interval: float,
                 max_speeds: dict[str, float]) -> None:
        super().__init__(spec, epoch_interval, max_speeds)
        self.smoother = VelocitySmoother(spec.intercept_accel, self.dt)

    def reset(self) -> None:
        super().reset()
        self.smoother.reset()

    def commands(self, estimate: Estimate) -> dict[str, VelocityCommand]:
        """As the cubic law's, on the smoothed target velocity."""
        if not np.all(np.isfinite(np.asarray(estimate.position, dtype=float))):
            return {}
        v = self.smoother.update(np.asarray(estimate.velocity, dtype=float))
        return super().commands(dataclasses.replace(estimate, velocity=v))

    def aim_radius(self, rel: np.ndarray, cov: np.ndarray | None) -> float:
        """The capture radius less intercept_sigmas standard deviations of the target
        estimate along the line of sight (what a noisy fix may hide), never below 0."""
        s = self.spec
        if cov is None:
            return s.capture_radius
        r = float(np.linalg.norm(rel))
        u = rel / r if r > 0 else np.zeros_like(rel)
        sigma = math.sqrt(max(float(u @ cov @ u), 0.0)) if r > 0 else math.sqrt(
            max(float(np.trace(cov)), 0.0))
        return max(s.capture_radius - s.intercept_sigmas * sigma, 0.0)

    def command(self, mobile: str, y: np.ndarray, v: np.ndarray, z: np.ndarray,
                cov: np.ndarray | None = None) -> VelocityCommand:
        s, dt = self.spec, self.dt
        mu_max = self.max_speeds[mobile]
        rel = y - z
        r = float(np.linalg.norm(rel))
        landing = rel + dt * v  # where the target will be after this epoch
        if float(np.linalg.norm(landing)) <= mu_max * dt:
            velocity = landing / dt  # safeguard 3: land on it, then follow
        else:
            tau = meeting_time(rel, v, mu_max, self.aim_radius(rel, cov))
            tau = s.intercept_horizon if tau is None else min(tau, s.intercept_horizon)
            meet = rel + tau * v
            norm = float(np.linalg.norm(meet))
            velocity = meet * (mu_max / norm) if norm > 0 else landing / dt
        velocity = cap_speed(velocity, mu_max)
        return VelocityCommand(mobile=mobile, velocity=velocity, mode=s.mode,
                               range_estimate=r)


NAVIGATORS = {CubicNavigator.law: CubicNavigator, InterceptNavigator.law: InterceptNavigator}


def navigator_for_scenario(sc: Scenario) -> CubicNavigator:
    """The navigator of the scenario's navigation.law (simulator and navigator service)."""
    return NAVIGATORS[sc.navigation.law].for_scenario(sc)
