"""Mobile sensor navigation: the cubic law, eq. (8), in capture and keep-distance modes.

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
"""

from __future__ import annotations

import math

import numpy as np

from .model import Estimate, VelocityCommand
from .scenario import NavigationSpec, Scenario
from .world import cap_speed


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    return float(math.atan2(math.sin(a), math.cos(a)))


class CubicNavigator:
    """Turns each estimate into a velocity command per mobile sensor (never reads truth)."""

    def __init__(self, spec: NavigationSpec, epoch_interval: float,
                 max_speeds: dict[str, float]):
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
        out = {}
        for k, z in estimate.mobiles.items():
            z = np.asarray(z, dtype=float)
            if k in self.max_speeds and np.all(np.isfinite(z)):
                out[k] = self.command(k, y, v, z)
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

    def command(self, mobile: str, y: np.ndarray, v: np.ndarray,
                z: np.ndarray) -> VelocityCommand:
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
