"""The entity layout of a run's recording: paths and styling, one small function each.

Paths are given without the leading "/"; `<k>` is a mobile's index ("mobile/1" -> k = 1).
docs/recording.md has the table; the writer (writer.py) and the blueprint (blueprint.py)
name entities only through these functions.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

# ------------------------------------------------------------------------------ colours

TARGET_COLOR_TRUTH = (44, 160, 44)  # green
TARGET_COLOR_ESTIMATE = (214, 39, 40)  # red
SDP_COLOR = (255, 187, 120)  # light orange: the SDP's prior-free fix
ANCHOR_COLOR = (90, 90, 90)
CAPTURE_COLOR = (44, 160, 44, 110)
LATENCY_COLOR = (148, 103, 189)
LATE_COLOR = (214, 39, 40)
N_TOA_COLOR = (31, 119, 180)
# Per-mobile hues (tab10 without green and red, which are the target's).
MOBILE_PALETTE = [
    (31, 119, 180),  # blue
    (255, 127, 14),  # orange
    (23, 190, 207),  # cyan
    (227, 119, 194),  # pink
    (140, 86, 75),  # brown
    (188, 189, 34),  # olive
    (127, 127, 127),  # grey
    (148, 103, 189),  # purple
]
SOLVE_PALETTE = [(23, 190, 207), (255, 127, 14), (140, 86, 75), (188, 189, 34), (227, 119, 194)]
REJECT_PALETTE = [(214, 39, 40), (255, 127, 14), (148, 103, 189), (140, 86, 75), (127, 127, 127)]

# radii in UI points: rr.Radius.ui_points(x) is -x (Rerun's convention)
POINT_TRUTH = -6.0
POINT_ESTIMATE = -4.5
POINT_SDP = -3.5
POINT_ANCHOR = -5.0
LINE_TRUTH = -1.5
LINE_ESTIMATE = -1.0
LINE_COVARIANCE = -0.75

COVARIANCE_SIGMAS = 2.0  # the ellipse drawn is the 2-sigma contour (about 86 % in 2-D)
_CIRCLE = np.linspace(0.0, 2.0 * math.pi, 49)
UNIT_CIRCLE = np.column_stack([np.cos(_CIRCLE), np.sin(_CIRCLE)])


def mobile_colors(k: int) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """(truth colour, estimate colour) of mobile k: a saturated hue and a lighter tint of it."""
    base = MOBILE_PALETTE[k % len(MOBILE_PALETTE)]
    light = tuple(int(round(c + 0.45 * (255 - c))) for c in base)
    return base, light  # type: ignore[return-value]


def emitter_colors(emitter: str) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    kind, _, index = emitter.partition("/")
    if kind == "target":
        return TARGET_COLOR_TRUTH, TARGET_COLOR_ESTIMATE
    return mobile_colors(int(index))


def emitter_label(emitter: str) -> str:
    kind, _, index = emitter.partition("/")
    if kind == "target":
        return "target" if index in ("", "0") else emitter
    return f"mobile {index}"


# ------------------------------------------------------------------------------ paths


def world_path(emitter: str) -> str:
    """Entity prefix of an emitter: "target/0" -> "world/target", "mobile/2" -> "world/mobile/2".

    (Further targets, "target/1", would be "world/target/1".)
    """
    kind, _, index = emitter.partition("/")
    if kind == "target":
        return "world/target" if index in ("", "0") else f"world/target/{index}"
    if kind == "mobile" and index.isdigit():
        return f"world/mobile/{index}"
    raise ValueError(f"not an emitter id: {emitter!r}")


def _suffix(emitter: str) -> str:
    """"target" for target/0, "target/1", "mobile/<k>" for the metrics paths."""
    kind, _, index = emitter.partition("/")
    if kind == "target":
        return "target" if index in ("", "0") else f"target/{index}"
    return f"mobile/{index}"


def error_path(emitter: str) -> str:
    """|estimate - truth| (m): metrics/error/target, metrics/error/mobile/<k>."""
    return f"metrics/error/{_suffix(emitter)}"


def bound_path(emitter: str) -> str:
    """The tracker's 2-sigma radius 2 sqrt(trace C) (m), beside the error."""
    return f"metrics/error/bound/{_suffix(emitter)}"


def sdp_error_path(emitter: str) -> str:
    """|SDP fix - truth| (m), beside the tracker's error."""
    return f"metrics/error/sdp/{_suffix(emitter)}"


def nees_path(emitter: str) -> str:
    """e' C^-1 e of the tracker's covariance."""
    return f"metrics/nees/{_suffix(emitter)}"


def mobile_index(mobile: str) -> int:
    kind, _, index = mobile.partition("/")
    if kind != "mobile" or not index.isdigit():
        raise ValueError(f"not a mobile id: {mobile!r}")
    return int(index)


def safe_segment(s: str) -> str:
    """Entity path parts: keep ids like "anchor/3" as two parts, drop anything odd."""
    return "".join(c if (c.isalnum() or c in "/_-.") else "_" for c in s)


def toa_path(receiver: str, emitter: str) -> str:
    return f"toa/{safe_segment(receiver)}/{safe_segment(emitter)}"


def solve_path(estimator: str) -> str:
    return f"metrics/solve_time/{safe_segment(estimator or 'estimator').replace('/', '_')}"


def rejected_path(reason: str) -> str:
    return f"metrics/rejected/{safe_segment(reason).replace('/', '_')}"


ANCHORS = "world/anchors"
CAPTURE_ZONE = "world/target/capture_zone"
LATENCY = "metrics/latency/fusion"
N_TOA = "metrics/n_toa"
LATE = "metrics/late_samples"
CAPTURE_RADIUS = "metrics/range/capture_radius"
STATUS = "fusion/status"
EVENTS = "events"
# the data summaries are rebuilt from (not drawn): messages in full precision, each
# segment's state (counters, stalls, drops, how it stopped), the run's facts
MESSAGES = "recorder/messages"  # recorder/messages/<kind>
RUN_INFO = "recorder/run"
COUNTERS = "recorder/counters"
STOP = "recorder/stop"
BLOB = "msgpack"  # the component that holds the bytes


def range_path(k: int) -> str:
    return f"metrics/range/{k}"


def true_range_path(k: int) -> str:
    return f"metrics/range/true/{k}"


def trail_paths(mobiles: Iterable[object]) -> list[str]:
    """The trail entities the blueprint shows over (-inf, cursor]."""
    out = ["world/target/truth_trail", "world/target/estimate_trail"]
    for k in mobiles:
        out += [f"world/mobile/{k}/truth_trail", f"world/mobile/{k}/estimate_trail"]
    return out


# ------------------------------------------------------------------------------ geometry


def ellipse(center: ArrayLike, cov: ArrayLike, sigmas: float = COVARIANCE_SIGMAS
            ) -> np.ndarray | None:
    """The sigmas-contour of a 2-D covariance as a closed polyline (49 x 2), None if the
    covariance is not positive semi-definite and finite."""
    c = np.asarray(cov, dtype=float)[:2, :2]
    if not np.all(np.isfinite(c)):
        return None
    w, v = np.linalg.eigh(0.5 * (c + c.T))
    if w[0] < -1e-12 * max(1.0, abs(w[1])):
        return None
    axes = sigmas * np.sqrt(np.clip(w, 0.0, None))
    return np.asarray(center, dtype=float)[:2] + (UNIT_CIRCLE * axes) @ v.T


def ellipsoid(cov: ArrayLike, sigmas: float = COVARIANCE_SIGMAS
              ) -> tuple[np.ndarray, np.ndarray] | None:
    """(half sizes, rotation quaternion xyzw) of a 3-D covariance's sigmas-ellipsoid, None
    if it is not positive semi-definite and finite."""
    c = np.asarray(cov, dtype=float)[:3, :3]
    if not np.all(np.isfinite(c)):
        return None
    w, v = np.linalg.eigh(0.5 * (c + c.T))
    if w[0] < -1e-12 * max(1.0, abs(w[2])):
        return None
    if np.linalg.det(v) < 0:
        v[:, 0] = -v[:, 0]
    return sigmas * np.sqrt(np.clip(w, 0.0, None)), _quaternion(v)


def _quaternion(r: np.ndarray) -> np.ndarray:
    """xyzw quaternion of a rotation matrix (Shepperd's method)."""
    t = np.trace(r)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1e-300, 1.0 + r[i, i] - r[j, j] - r[k, k]))
        q = [0.0, 0.0, 0.0, (r[k, j] - r[j, k]) / s]
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
    return np.asarray(q, dtype=float)
