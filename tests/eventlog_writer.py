"""Test helpers: write Crazyflie SD-card event logs (the format `toatrack.eventlog` reads)
and synthetic flights with a known truth, so no test needs the UTIL dataset."""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

# the declarations of the UTIL flight logs that the readers use (ids as in those logs)
TDOA = (9, "estTDOA", (("idA", "B"), ("idB", "B"), ("distanceDiff", "f")))
POSE = (6, "estPose", tuple((f"locSrv.{c}", "f") for c in ("x", "y", "z", "qx", "qy", "qz",
                                                            "qw")))
ACC = (1, "estAcceleration", (("acc.x", "f"), ("acc.y", "f"), ("acc.z", "f")))
EMPTY = (0, "estAbsoluteHeight", ())
TYPES = (EMPTY, ACC, POSE, TDOA)

Decl = tuple[int, str, tuple[tuple[str, str], ...]]


def header(types: Sequence[Decl] = TYPES, version: int = 2) -> bytes:
    out = bytearray([0xBC]) + struct.pack("<HH", version, len(types))
    for tid, name, variables in types:
        out += struct.pack("<H", tid) + name.encode() + b"\0" + struct.pack("<H", len(variables))
        for vname, code in variables:
            out += f"{vname}({code})".encode() + b"\0"
    return bytes(out)


def record(decl: Decl, timestamp_us: int, *values: float) -> bytes:
    tid, _, variables = decl
    fmt = "<HQ" + "".join(c for _, c in variables)
    return struct.pack(fmt, tid, int(timestamp_us), *values)


def eventlog(records: Iterable[bytes], types: Sequence[Decl] = TYPES, version: int = 2,
             crc: bool = True) -> bytes:
    body = header(types, version) + b"".join(records)
    if version >= 2 and crc:
        body += struct.pack("<I", zlib.crc32(body))
    return body


def anchors_box() -> np.ndarray:
    """8 anchors at two heights around a 7 x 8 x 3 m room (like the UTIL constellations)."""
    return np.array([[-3.0, -4.0, 0.2], [-3.2, 3.8, 2.9], [3.7, 3.7, 0.2], [4.1, -4.3, 3.2],
                     [-3.0, -4.4, 3.0], [3.9, -3.8, 0.2], [4.1, 3.9, 3.1], [-3.2, 3.3, 0.2]])


def circle(t: np.ndarray, takeoff: float = 2.0, landing: float = 22.0,
           radius: float = 1.5, omega: float = 0.6) -> np.ndarray:
    """A flight: on the floor at (radius, 0, 0.05), a 1 s climb to 1.5 m at takeoff, a
    circle, a 1 s descent at landing."""
    t = np.asarray(t, float)
    z = 0.05 + 1.45 * np.clip(t - takeoff, 0.0, 1.0) - 1.45 * np.clip(t - landing, 0.0, 1.0)
    ph = omega * np.clip(t - takeoff - 1.0, 0.0, landing - takeoff - 1.0)
    return np.stack([radius * np.cos(ph), radius * np.sin(ph), z], 1)


def synthetic_flight(seed: int = 0, duration: float = 24.0, rate: float = 300.0,
                     noise: float = 0.05, glitch_every: int = 0, mode: str = "TDOA2",
                     pose_rate: float = 100.0) -> tuple[bytes, np.ndarray, dict]:
    """(event log bytes, anchors, truth) of a circle flight: pairs at `rate` Hz of
    Gaussian noise `noise` (m), every `glitch_every`-th pair off by -150 .. -300 m; pose
    records of the vehicle (the tag offset removed, identity attitude)."""
    from toatrack.flights import TAG_OFFSET

    rng = np.random.default_rng(seed)
    an = anchors_box()
    n = len(an)
    tt = np.sort(rng.uniform(0.0, duration, int(duration * rate)))
    x = circle(tt)
    if mode == "TDOA2":
        a = rng.integers(0, n, len(tt))
        b = (a + 1) % n
    else:
        a = rng.integers(0, n, len(tt))
        b = (a + rng.integers(1, n, len(tt))) % n
    d = np.linalg.norm(an[b] - x, axis=1) - np.linalg.norm(an[a] - x, axis=1)
    d = d + noise * rng.standard_normal(len(tt))
    glitched = np.zeros(len(tt), bool)
    if glitch_every:
        glitched[glitch_every::glitch_every] = True
        d[glitched] -= rng.uniform(150.0, 300.0, int(glitched.sum()))
    tp = np.arange(0.0, duration, 1.0 / pose_rate)
    xp = circle(tp) - TAG_OFFSET
    recs = [(float(ti), record(TDOA, round(ti * 1e6), int(ai), int(bi), float(di)))
            for ti, ai, bi, di in zip(tt, a, b, d, strict=True)]
    recs += [(float(ti), record(POSE, round(ti * 1e6), *pi, 0.0, 0.0, 0.0, 1.0))
             for ti, pi in zip(tp, xp, strict=True)]
    recs.sort(key=lambda r: r[0])
    truth = {"t": tt, "position": x, "a": a, "b": b, "d": d, "glitched": glitched,
             "takeoff": 2.0, "landing": 23.0}
    return eventlog(r for _, r in recs), an, truth


def write_flight(folder: Path, seed: int = 0, **kw) -> tuple[Path, Path, dict]:
    """A synthetic flight written as `folder/flight.log` and `folder/anchors.npz`."""
    folder.mkdir(parents=True, exist_ok=True)
    data, an, truth = synthetic_flight(seed, **kw)
    log = folder / "flight.log"
    log.write_bytes(data)
    npz = folder / "anchors.npz"
    np.savez(npz, an_pos=an, an_quat=np.tile([0.0, 0.0, 0.0, 1.0], (len(an), 1)))
    return log, npz, truth
