"""Target trajectories: position and velocity as pure functions of time.

The paper names the shapes (sinusoid, cubic, semicircle) but not their parameters; the
scenario files carry them. In 3-D the path is horizontal: at the height of `start`
(sinusoid, cubic), of `center` (semicircle), or through the 3-D waypoints as given. The
semicircle keeps circling after its half turn; a scenario picks speed and epochs so that
the run covers half a circle. Waypoints may carry a speed per segment and a rest per
waypoint (`speeds`, `pauses`): stops, reversals and speed changes for the scene generator
(scenes.py); without them the path is the constant-speed one, computed as before.
"""

from __future__ import annotations

import math

import numpy as np

from .scenario import Cubic, Semicircle, Sinusoid, TargetSpec, Waypoints


class Trajectory:
    """Evaluates a TargetSpec: `state(t) -> (position, velocity)`."""

    def __init__(self, spec: TargetSpec):
        self.spec = spec
        start = np.asarray(spec.start, dtype=float)
        dim = len(start)
        self.dim = dim
        heading = float(spec.heading) if isinstance(spec, Sinusoid | Cubic) else 0.0
        u = np.zeros(dim)
        u[0], u[1] = math.cos(heading), math.sin(heading)
        n = np.zeros(dim)
        n[0], n[1] = -u[1], u[0]
        self._u, self._n = u, n
        self._start = start
        self._legs: list[tuple[float, float, np.ndarray, np.ndarray]] = []
        if isinstance(spec, Waypoints):
            self._wps = np.array(spec.waypoints, dtype=float)
            seg = np.linalg.norm(np.diff(self._wps, axis=0), axis=1)
            self._cum = np.concatenate([[0.0], np.cumsum(seg)])
            if spec.speeds or spec.pauses:
                self._legs = _legs(self._wps, list(spec.speeds) or [spec.speed] * len(seg),
                                   list(spec.pauses) or [0.0] * len(self._wps))
                self._leg_starts = np.array([leg[0] for leg in self._legs])
        if isinstance(spec, Semicircle):
            self._center = np.asarray(spec.center, dtype=float)
            rel = start - self._center
            self._radius = float(np.linalg.norm(rel[:2]))
            self._angle0 = math.atan2(rel[1], rel[0])

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        s = self.spec
        if isinstance(s, Sinusoid):
            d = s.speed * t
            k = 2.0 * math.pi / s.wavelength
            pos = self._start + d * self._u + s.amplitude * math.sin(k * d) * self._n
            vel = s.speed * (self._u + s.amplitude * k * math.cos(k * d) * self._n)
            return pos, vel
        if isinstance(s, Cubic):
            d = s.speed * t
            span, c3, c1 = s.cubic_span, s.cubic_coefficient, s.cubic_linear

            def lateral(dd: float) -> float:
                xi = dd / span - 0.5
                return span * (c3 * xi**3 - c1 * xi)

            def slope(dd: float) -> float:
                xi = dd / span - 0.5
                return 3.0 * c3 * xi**2 - c1

            pos = self._start + d * self._u + (lateral(d) - lateral(0.0)) * self._n
            vel = s.speed * (self._u + slope(d) * self._n)
            return pos, vel
        if isinstance(s, Semicircle):
            w = s.speed / self._radius  # counter-clockwise
            a = self._angle0 + w * t
            pos = self._center.copy()
            pos[0] += self._radius * math.cos(a)
            pos[1] += self._radius * math.sin(a)
            vel = np.zeros(self.dim)
            vel[0] = -s.speed * math.sin(a)
            vel[1] = s.speed * math.cos(a)
            return pos, vel
        if isinstance(s, Waypoints) and self._legs:
            return self._leg_state(t)
        if isinstance(s, Waypoints):
            d = s.speed * t
            wps, cum = self._wps, self._cum
            if d >= cum[-1]:
                return wps[-1].copy(), np.zeros(self.dim)
            i = int(np.searchsorted(cum, d, side="right") - 1)
            seg = wps[i + 1] - wps[i]
            length = cum[i + 1] - cum[i]
            f = (d - cum[i]) / length
            return wps[i] + f * seg, s.speed * seg / length
        raise ValueError(f"unknown trajectory {s!r}")

    def _leg_state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity on the timed legs (moves and rests) at time t."""
        i = int(np.searchsorted(self._leg_starts, t, side="right") - 1)
        t0, t1, p0, p1 = self._legs[max(i, 0)]
        if i < 0 or t >= t1:  # before the first leg cannot happen (t0 = 0); after the last
            return (p1 if i >= 0 else p0).copy(), np.zeros(self.dim)
        f = (t - t0) / (t1 - t0)
        return p0 + f * (p1 - p0), (p1 - p0) / (t1 - t0)

    def duration(self) -> float | None:
        """Time to the end of the path (waypoints: then at rest); None if it never ends."""
        s = self.spec
        if not isinstance(s, Waypoints):
            return None
        if self._legs:
            return self._legs[-1][1]
        return float(self._cum[-1] / s.speed)


def _legs(wps: np.ndarray, speeds: list[float], pauses: list[float]
          ) -> list[tuple[float, float, np.ndarray, np.ndarray]]:
    """Timed legs (start, end, from, to): a rest (from == to) wherever a pause is given,
    a move at its segment's speed between waypoints (zero-length segments skipped)."""
    legs = []
    t = 0.0
    for i, p in enumerate(wps):
        if pauses[i] > 0:
            legs.append((t, t + pauses[i], p, p))
            t += pauses[i]
        if i + 1 < len(wps):
            length = float(np.linalg.norm(wps[i + 1] - p))
            if length > 0:
                dt = length / speeds[i]
                legs.append((t, t + dt, p, wps[i + 1]))
                t += dt
    if not legs:
        legs.append((0.0, 0.0, wps[0], wps[0]))
    return legs
