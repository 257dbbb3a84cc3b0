"""Recorded UWB flights: a stream of TDOA pairs, surveyed anchors, and the truth.

A flight is what the UTIL dataset (Zhao, Goudar, Qiao, Schoellig, IJRR 43(10), 2024)
recorded on a Crazyflie: every `estTDOA` event (anchor ids A and B and the measured
distance difference |a_B - p| - |a_A - p| in metres, at its own on-board timestamp) and the
Vicon pose sent to the vehicle (`estPose`, ~280 Hz; a quaternion of norm < 0.5 means the
motion capture was not streaming yet). The truth is the tag's position: the pose's
position plus the rotated body-frame offset `TAG_OFFSET` of the UWB antenna.

Sources: the raw SD-card event log (`eventlog.py`) or the dataset's released CSV layout
(columns of unequal length, NaN-padded: `t_tdoa, idA, idB, tdoa_meas, ..., t_pose, pose_x,
pose_y, pose_z, pose_qx, pose_qy, pose_qz, pose_qw`), and the anchor survey (`.npz` with
`an_pos`, anchors x 3, in the Vicon frame). A bad input raises `FlightError` with a
one-line message (the CLI prints it and exits 2). The dataset has no licence: nothing of it
is in this project; these functions read the paths a user gives.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from .eventlog import EventLogError, read_eventlog

TAG_OFFSET = np.array([-0.01245, 0.00127, 0.0908])  # the UWB antenna in the body frame (m)
TAKEOFF_HEIGHT = 0.3  # m: truth above this is "in the air" (the benchmark's protocol)
MODES = ("TDOA2", "TDOA3")


class FlightError(ValueError):
    """A flight that cannot be read or used; the message is one line."""


@dataclass(frozen=True)
class Pairs:
    """TDOA pair measurements in time order: t (s), anchor ids a, b, and d (m) =
    |anchor_b - p| - |anchor_a - p| measured."""

    t: np.ndarray
    a: np.ndarray
    b: np.ndarray
    d: np.ndarray

    def __len__(self) -> int:
        return len(self.t)

    def window(self, t0: float, t1: float) -> Pairs:
        """The pairs with t0 <= t < t1."""
        i, j = np.searchsorted(self.t, [t0, t1])
        return Pairs(self.t[i:j], self.a[i:j], self.b[i:j], self.d[i:j])


@dataclass(frozen=True)
class Truth:
    """The tag's true position (motion capture), t (s) and position (n, 3)."""

    t: np.ndarray
    position: np.ndarray

    def at(self, t: np.ndarray) -> np.ndarray:
        """Linearly interpolated positions at times t (n, 3)."""
        t = np.asarray(t, float)
        return np.stack([np.interp(t, self.t, self.position[:, k]) for k in range(3)], 1)

    def takeoff(self, height: float = TAKEOFF_HEIGHT) -> float | None:
        """First time the tag is above `height` (None: it never is)."""
        up = np.flatnonzero(self.position[:, 2] > height)
        return None if up.size == 0 else float(self.t[up[0]])

    def landing(self, height: float = TAKEOFF_HEIGHT) -> float | None:
        """Last time the tag is above `height`."""
        up = np.flatnonzero(self.position[:, 2] > height)
        return None if up.size == 0 else float(self.t[up[-1]])


@dataclass(frozen=True)
class Flight:
    """One recorded flight (see the module docstring)."""

    name: str
    anchors: np.ndarray  # (N, 3)
    pairs: Pairs
    truth: Truth | None
    mode: str  # TDOA2 | TDOA3 (detected from the pairs unless given)

    @property
    def duration(self) -> float:
        return float(self.pairs.t[-1] - self.pairs.t[0]) if len(self.pairs) else 0.0

    @property
    def rate(self) -> float:
        """Pair measurements per second over the log."""
        return len(self.pairs) / self.duration if self.duration > 0 else 0.0


def detect_mode(a: np.ndarray, b: np.ndarray, n_anchors: int) -> str:
    """TDOA2 (the tag pairs each anchor with the next in the slot order, a few others)
    or TDOA3 (random pairs): TDOA2 if most pairs are consecutive ids."""
    if len(a) == 0:
        return "TDOA2"
    consecutive = np.mean((b - a) % n_anchors == 1)
    return "TDOA2" if consecutive > 0.6 else "TDOA3"


def rotate(quaternion: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate body-frame vector v by unit quaternions (n, 4) in (x, y, z, w) order."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(quaternion).apply(v)


def tag_truth(t: np.ndarray, position: np.ndarray, quaternion: np.ndarray,
              offset: np.ndarray = TAG_OFFSET) -> Truth | None:
    """The tag's truth from vehicle poses; samples with |q| < 0.5 (not streaming) and
    non-finite ones dropped; None if nothing is left."""
    q = np.asarray(quaternion, float)
    p = np.asarray(position, float)
    ok = (np.linalg.norm(q, axis=1) >= 0.5) & np.isfinite(p).all(1) & np.isfinite(q).all(1)
    if not ok.any():
        return None
    order = np.argsort(np.asarray(t, float)[ok], kind="stable")
    tt = np.asarray(t, float)[ok][order]
    q = q[ok][order]
    q = q / np.linalg.norm(q, axis=1)[:, None]
    return Truth(tt, p[ok][order] + rotate(q, offset))


def load_anchors(path: str | Path) -> np.ndarray:
    """`an_pos` (N, 3) of an anchor survey `.npz`; FlightError if absent or malformed."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            if "an_pos" not in z:
                raise FlightError(f"{p}: no 'an_pos' array in the anchor survey "
                                  f"(has: {', '.join(z.files) or 'nothing'})")
            an = np.asarray(z["an_pos"], float)
    except FlightError:
        raise
    except (OSError, ValueError) as exc:
        raise FlightError(f"{p}: not an anchor survey (.npz): {exc}") from None
    if an.ndim != 2 or an.shape[1] != 3 or len(an) < 4 or not np.isfinite(an).all():
        raise FlightError(f"{p}: an_pos must be finite, N x 3 with N >= 4; got shape "
                          f"{an.shape}")
    return an


def _check_ids(a: np.ndarray, b: np.ndarray, n: int, source: str) -> None:
    bad = np.flatnonzero((a >= n) | (b >= n) | (a < 0) | (b < 0))
    if bad.size:
        i = int(bad[0])
        ident = int(a[i]) if not 0 <= a[i] < n else int(b[i])
        raise FlightError(f"{source}: unknown anchor id {ident} in TDOA sample {i} (the "
                          f"survey has {n} anchors: ids 0-{n - 1}); {bad.size} such samples")
    same = np.flatnonzero(a == b)
    if same.size:
        raise FlightError(f"{source}: TDOA sample {int(same[0])} pairs anchor {int(a[same[0]])} "
                          "with itself")


def _pairs(t: ArrayLike, a: ArrayLike, b: ArrayLike, d: ArrayLike, n: int, source: str
           ) -> Pairs:
    t, d = np.asarray(t, float), np.asarray(d, float)
    a, b = np.asarray(a).astype(np.int64), np.asarray(b).astype(np.int64)
    ok = np.isfinite(t) & np.isfinite(d)
    t, a, b, d = t[ok], a[ok], b[ok], d[ok]
    _check_ids(a, b, n, source)
    order = np.argsort(t, kind="stable")
    return Pairs(t[order], a[order], b[order], d[order])


def from_eventlog(path: str | Path, anchors: np.ndarray, name: str | None = None,
                  mode: str | None = None) -> Flight:
    """A flight from a raw SD-card event log (timestamps: microseconds -> seconds)."""
    p = Path(path)
    try:
        log = read_eventlog(p)
        td = log.event("estTDOA")
    except EventLogError as exc:
        raise FlightError(str(exc)) from None
    for col in ("idA", "idB", "distanceDiff"):
        if col not in td:
            raise FlightError(f"{p}: estTDOA has no variable {col!r}")
    if len(td["timestamp"]) == 0:
        raise FlightError(f"{p}: no estTDOA record: not a TDOA flight")
    pairs = _pairs(td["timestamp"] / 1e6, td["idA"], td["idB"], td["distanceDiff"],
                   len(anchors), str(p))
    truth = None
    try:
        pose = log.event("estPose")
    except EventLogError:
        pose = {}
    keys = [f"locSrv.{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    if pose and all(k in pose for k in keys) and len(pose["timestamp"]):
        cols = [np.asarray(pose[k], float) for k in keys]
        truth = tag_truth(pose["timestamp"] / 1e6, np.stack(cols[:3], 1), np.stack(cols[3:], 1))
    return Flight(name or p.name, anchors, pairs, truth,
                  mode or detect_mode(pairs.a, pairs.b, len(anchors)))


_CSV_TDOA = ("t_tdoa", "idA", "idB", "tdoa_meas")
_CSV_POSE = ("t_pose", "pose_x", "pose_y", "pose_z", "pose_qx", "pose_qy", "pose_qz", "pose_qw")


def from_csv(path: str | Path, anchors: np.ndarray, name: str | None = None,
             mode: str | None = None) -> Flight:
    """A flight from the dataset's released CSV layout (seconds, metres)."""
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader, [])]
            missing = [c for c in _CSV_TDOA if c not in header]
            if missing:
                raise FlightError(f"{p}: not a flight CSV: no column(s) {', '.join(missing)}")
            want = [c for c in (*_CSV_TDOA, *_CSV_POSE) if c in header]
            idx = {c: header.index(c) for c in want}
            cols: dict[str, list[float]] = {c: [] for c in want}
            for line_no, row in enumerate(reader, start=2):
                for c, i in idx.items():
                    cell = row[i].strip() if i < len(row) else ""
                    if cell:
                        try:
                            cols[c].append(float(cell))
                        except ValueError:
                            raise FlightError(f"{p}: line {line_no}, column {c}: not a "
                                              f"number: {cell!r}") from None
                    else:
                        cols[c].append(math.nan)
    except OSError as exc:
        raise FlightError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise FlightError(f"{p}: not a text CSV file") from None
    arr = {c: np.asarray(v, float) for c, v in cols.items()}
    n = min(int(np.isfinite(arr[c]).sum()) for c in _CSV_TDOA)
    if n == 0:
        raise FlightError(f"{p}: no TDOA rows")
    fin = np.isfinite(arr["t_tdoa"])
    tdoa = [arr[c][fin] for c in _CSV_TDOA]
    if any(np.isnan(x).any() for x in tdoa[1:]):
        raise FlightError(f"{p}: TDOA columns of unequal length (a row misses idA, idB or "
                          "tdoa_meas)")
    a, b = tdoa[1], tdoa[2]
    if np.any(a != np.round(a)) or np.any(b != np.round(b)):
        raise FlightError(f"{p}: idA/idB must be integers")
    pairs = _pairs(tdoa[0], a, b, tdoa[3], len(anchors), str(p))
    truth = None
    if all(c in arr for c in _CSV_POSE):
        ok = np.isfinite(arr["t_pose"])
        pose = np.stack([arr[c][ok] for c in _CSV_POSE], 1)
        truth = tag_truth(pose[:, 0], pose[:, 1:4], pose[:, 4:8])
    return Flight(name or p.stem, anchors, pairs, truth,
                  mode or detect_mode(pairs.a, pairs.b, len(anchors)))


def load_flight(path: str | Path, anchors: str | Path | np.ndarray, name: str | None = None,
                mode: str | None = None) -> Flight:
    """A flight from an event log or a released CSV (by its first byte), with the anchor
    survey (a path to the .npz or the array). FlightError on anything wrong."""
    an = anchors if isinstance(anchors, np.ndarray) else load_anchors(anchors)
    p = Path(path)
    try:
        with p.open("rb") as fh:
            head = fh.read(256)
    except OSError as exc:
        raise FlightError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if mode is not None and mode not in MODES:
        raise FlightError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if p.suffix.lower() == ".csv" or _looks_like_csv(head):
        return from_csv(p, an, name, mode)
    return from_eventlog(p, an, name, mode)


def _looks_like_csv(head: bytes) -> bool:
    """Text whose first line has a comma (an event log starts with the byte 0xBC)."""
    if head[:1] == bytes([0xBC]):
        return False
    try:
        first = head.decode("ascii").splitlines()[0] if head else ""
    except UnicodeDecodeError:
        return False
    return "," in first
