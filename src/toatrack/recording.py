"""Rerun recordings of one run: the single place that knows the entity layout (design §5).

Both the offline simulator (`toatrack simulate --rrd OUT`) and the distributed recorder
service write through `RunRecording`, so a run looks the same in the viewer whichever
produced it:

    with RunRecording("example1-wmma-seed0", "run.rrd", dimension=2, capture_radius=0.5) as rec:
        install_close_on_signal(rec)            # SIGTERM / Ctrl-C still leave a valid file
        rec.log_anchors({"anchor/0": [0, 0], ...})
        rec.log_truth(j, "target/0", p, v)
        rec.log_toa(j, "anchor/3", "target/0", toa)
        rec.log_estimate(j, estimate, latency_s=0.004)
        rec.log_command(j, cmd)

Entity layout (paths without the leading "/"; `<k>` is the mobile's index):

    world/anchors                      Points (static, labelled "anchor/i")
    world/target/truth                 Points        world/target/truth_trail      LineStrips
    world/target/estimate              Points        world/target/estimate_trail   LineStrips
    world/target/capture_zone          LineStrips (circle of the capture radius around the truth)
    world/mobile/<k>/truth             Points        world/mobile/<k>/truth_trail  LineStrips
    world/mobile/<k>/estimate          Points        world/mobile/<k>/estimate_trail LineStrips
    world/mobile/<k>/command           Arrows (from the mobile's estimate, 1 s of travel)
    metrics/error/target               Scalars (m)   metrics/error/mobile/<k>      Scalars (m)
    metrics/latency/fusion             Scalars (ms)  metrics/solve_time/<estimator> Scalars (ms)
    metrics/range/<k>                  Scalars (m, the navigator's range estimate)
    metrics/range/true/<k>             Scalars (m, true mobile-target range, from truth)
    metrics/range/capture_radius       Scalars (m, constant line)
    metrics/late_samples               Scalars (cumulative count of late TOA samples)
    metrics/n_toa                      Scalars (TOA samples the estimate used)
    toa/<receiver>/<emitter>           Scalars (s), e.g. toa/anchor/3/target/0
    fusion/status                      AnyValues (status, estimator, iterations, missing, detail;
                                       logged when any of them changes)
    events                             TextLog (late samples, degraded epochs, mode changes, ...)

Trails are logged as one segment per epoch (previous point -> current point); the default
blueprint shows the trail entities over the visible time range (-inf, cursor], so the viewer
draws the whole path up to the time cursor at O(1) cost per epoch.

Timelines: `epoch` (sequence) on every temporal row; `time` (timestamp, the sender's wall
clock) on rows logged with `wall_time`. Rerun's automatic `log_time` is turned off.

Cost per call: TOA samples are buffered and written in columns (`send_columns`) every
`toa_batch` samples or `toa_flush_s` seconds, at close() and at flush(); everything else is a
direct `log` with styling (colours, radii, labels, series names) logged once, statically.
"""

from __future__ import annotations

import atexit
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

if TYPE_CHECKING:
    from . import model

__all__ = [
    "RunRecording",
    "default_blueprint",
    "install_close_on_signal",
    "read_entities",
    "read_static_entities",
    "read_events",
    "verify",
    "optimize",
    "rerun_executable",
    "world_path",
    "TARGET_COLOR_TRUTH",
    "TARGET_COLOR_ESTIMATE",
    "mobile_colors",
]

# ------------------------------------------------------------------------------ styling

TARGET_COLOR_TRUTH = (44, 160, 44)  # green
TARGET_COLOR_ESTIMATE = (214, 39, 40)  # red
ANCHOR_COLOR = (90, 90, 90)
CAPTURE_COLOR = (44, 160, 44, 110)
LATENCY_COLOR = (148, 103, 189)
# Per-mobile hues (tab10 without green and red, which are the target's).
_MOBILE_PALETTE = [
    (31, 119, 180),  # blue
    (255, 127, 14),  # orange
    (23, 190, 207),  # cyan
    (227, 119, 194),  # pink
    (140, 86, 75),  # brown
    (188, 189, 34),  # olive
    (127, 127, 127),  # grey
    (148, 103, 189),  # purple
]
_SOLVE_PALETTE = [(23, 190, 207), (255, 127, 14), (140, 86, 75), (188, 189, 34), (227, 119, 194)]

_POINT_TRUTH = rr.Radius.ui_points(6.0)
_POINT_ESTIMATE = rr.Radius.ui_points(4.5)
_POINT_ANCHOR = rr.Radius.ui_points(5.0)
_LINE_TRUTH = rr.Radius.ui_points(1.5)
_LINE_ESTIMATE = rr.Radius.ui_points(1.0)

_UNIT_CIRCLE = np.column_stack(
    [np.cos(np.linspace(0.0, 2.0 * math.pi, 49)), np.sin(np.linspace(0.0, 2.0 * math.pi, 49))]
)
_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")


def mobile_colors(k: int) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
    """(truth colour, estimate colour) of mobile k: a saturated hue and a lighter tint of it."""
    base = _MOBILE_PALETTE[k % len(_MOBILE_PALETTE)]
    light = tuple(int(round(c + 0.45 * (255 - c))) for c in base)
    return base, light  # type: ignore[return-value]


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


def _error_path(emitter: str) -> str:
    kind, _, index = emitter.partition("/")
    if kind == "target":
        return "metrics/error/target" if index in ("", "0") else f"metrics/error/target/{index}"
    return f"metrics/error/mobile/{index}"


def _mobile_index(mobile: str) -> int:
    kind, _, index = mobile.partition("/")
    if kind != "mobile" or not index.isdigit():
        raise ValueError(f"not a mobile id: {mobile!r}")
    return int(index)


def _safe_segment(s: str) -> str:
    # entity path parts: keep ids like "anchor/3" as two parts, drop anything odd
    return "".join(c if (c.isalnum() or c in "/_-.") else "_" for c in s)


# ------------------------------------------------------------------------------ fast path
# rr.log with archetype objects costs 40-90 us per call, most of it converting Python values;
# handing prebuilt Arrow arrays (of exactly the types Rerun's own batches use) halves that.


class _Arrow:
    __slots__ = ("array",)

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


_T_SCALAR = rr.components.ScalarBatch(0.0).as_arrow_array().type
_D_SCALAR = rr.Scalars.descriptor_scalars()


def _scalar(x: float) -> list[rr.DescribedComponentBatch]:
    return [rr.DescribedComponentBatch(_Arrow(pa.array([x], type=_T_SCALAR)), _D_SCALAR)]


class _Kind:
    """Arrow types and descriptors of the spatial archetypes of one dimension."""

    def __init__(self, dim: int) -> None:
        z = np.zeros(dim)
        if dim == 3:
            self.Points, self.Strips, self.Arrows = rr.Points3D, rr.LineStrips3D, rr.Arrows3D
            pos_t = rr.components.Position3DBatch([z]).as_arrow_array().type
            strip_t = rr.components.LineStrip3DBatch([np.zeros((2, 3))]).as_arrow_array().type
            vec_t = rr.components.Vector3DBatch([z]).as_arrow_array().type
        else:
            self.Points, self.Strips, self.Arrows = rr.Points2D, rr.LineStrips2D, rr.Arrows2D
            pos_t = rr.components.Position2DBatch([z]).as_arrow_array().type
            strip_t = rr.components.LineStrip2DBatch([np.zeros((2, 2))]).as_arrow_array().type
            vec_t = rr.components.Vector2DBatch([z]).as_arrow_array().type
        self.dim = dim
        self.pos_t, self.strip_t, self.vec_t = pos_t, strip_t, vec_t
        self.d_pos = self.Points.descriptor_positions()
        self.d_strips = self.Strips.descriptor_strips()
        self.d_origins = self.Arrows.descriptor_origins()
        self.d_vectors = self.Arrows.descriptor_vectors()

    def _fsl(self, flat: np.ndarray, t: pa.DataType) -> pa.Array:
        return pa.FixedSizeListArray.from_arrays(pa.array(flat.astype(np.float32)), type=t)

    def point(self, p: np.ndarray) -> list[rr.DescribedComponentBatch]:
        return [rr.DescribedComponentBatch(_Arrow(self._fsl(p, self.pos_t)), self.d_pos)]

    def strip(self, points: np.ndarray) -> list[rr.DescribedComponentBatch]:
        """One line strip through `points` (n x dim)."""
        vals = self._fsl(points.reshape(-1), self.strip_t.value_type)
        offsets = pa.array(np.array([0, len(points)], dtype=np.int32))
        arr = pa.ListArray.from_arrays(offsets, vals, type=self.strip_t)
        return [rr.DescribedComponentBatch(_Arrow(arr), self.d_strips)]

    def arrow(self, origin: np.ndarray, vector: np.ndarray) -> list[rr.DescribedComponentBatch]:
        return [
            rr.DescribedComponentBatch(_Arrow(self._fsl(origin, self.pos_t)), self.d_origins),
            rr.DescribedComponentBatch(_Arrow(self._fsl(vector, self.vec_t)), self.d_vectors),
        ]


# ------------------------------------------------------------------------------ blueprint


def default_blueprint(dimension: int = 2, mobiles: Iterable[int] = range(8)) -> rrb.Blueprint:
    """The map (2-D or 3-D view of `world/**`) beside the error, latency and range plots and
    the events log. Trail entities show the time range (-inf, cursor]; overrides need exact
    entity paths, so they are declared for the mobile indices in `mobiles`."""
    history = rrb.VisibleTimeRanges(
        timeline="epoch",
        start=rrb.TimeRangeBoundary.infinite(),
        end=rrb.TimeRangeBoundary.cursor_relative(),
    )
    trails = ["world/target/truth_trail", "world/target/estimate_trail"]
    for k in mobiles:
        trails += [f"world/mobile/{k}/truth_trail", f"world/mobile/{k}/estimate_trail"]
    overrides = {p: history for p in trails}
    if dimension == 3:
        world = rrb.Spatial3DView(origin="world", name="Map (3-D)", overrides=overrides)
    else:
        world = rrb.Spatial2DView(origin="world", name="Map", overrides=overrides)
    plots = rrb.Vertical(
        rrb.TimeSeriesView(origin="metrics/error", name="Position error (m)"),
        rrb.TimeSeriesView(
            origin="metrics",
            contents=["metrics/latency/**", "metrics/solve_time/**"],
            name="Fusion latency and solve time (ms)",
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(origin="metrics/range", name="Range to target (m)"),
            rrb.TimeSeriesView(origin="toa", name="TOA samples (s)"),
            rrb.TimeSeriesView(
                origin="metrics",
                contents=["metrics/n_toa", "metrics/late_samples"],
                name="TOA samples used / late",
            ),
        ),
        rrb.TextLogView(origin="events", name="Events"),
        row_shares=[3, 3, 3, 2],
    )
    return rrb.Blueprint(
        rrb.Horizontal(world, plots, column_shares=[3, 2]),
        # collapsed: the one-line time bar; following: the cursor starts at the latest epoch,
        # so a finished run opens showing the whole path (scrub back with the time bar)
        rrb.TimePanel(timeline="epoch", state="collapsed", play_state="following"),
        collapse_panels=True,
    )


# ------------------------------------------------------------------------------ recording


class RunRecording:
    """One run's Rerun recording, written to `path` through a file sink.

    Thread-safe: the recorder service may call it from several Zenoh callback threads.
    close() flushes and closes the file; it is idempotent and safe to call from a signal
    handler (see install_close_on_signal) and it also runs at interpreter exit.

    Optional keywords:
      mobiles: mobile indices the default blueprint declares trail overrides for (default 0..7)
      history: epochs of truth/estimates kept to compute errors when the other side arrives
      toa_batch, toa_flush_s: TOA samples are written in columns every toa_batch samples or
          toa_flush_s seconds (toa_batch <= 1: each sample is logged at once)
      late_event_every: rate limit of the `events` log: at most one line per this many epochs
          per receiver about late samples, per mobile about mode switches, and about a
          persisting degraded/predicted status (the next line counts the ones not shown)
      write_footer: passed to RecordingStream.save (footer = chunk manifest, kept in memory)
      blueprint: a blueprint to use instead of default_blueprint(...)
      flush_tick_s: Rerun's batcher writes a chunk per entity this often (its default 0.2 s
          makes ~5x more, smaller chunks; only a SIGKILL loses up to this much)
    """

    def __init__(
        self,
        run_id: str,
        path: Path | str,
        dimension: int = 2,
        app_id: str = "toatrack",
        capture_radius: float | None = None,
        *,
        mobiles: Iterable[int] | int | None = None,
        history: int = 512,
        toa_batch: int = 1024,
        toa_flush_s: float = 1.0,
        late_event_every: int = 10,
        write_footer: bool = True,
        blueprint: rrb.BlueprintLike | None = None,
        flush_tick_s: float = 1.0,
    ) -> None:
        if dimension not in (2, 3):
            raise ValueError(f"dimension must be 2 or 3, not {dimension!r}")
        self.run_id = run_id
        self.path = Path(path)
        self.dimension = dimension
        self.capture_radius = None if capture_radius is None else float(capture_radius)
        self._history = max(1, int(history))
        self._toa_batch = int(toa_batch)
        self._toa_flush_s = float(toa_flush_s)
        self._late_every = max(1, int(late_event_every))
        if mobiles is None:
            mobile_ids: list[int] = list(range(8))
        elif isinstance(mobiles, int):
            mobile_ids = list(range(mobiles))
        else:
            mobile_ids = [int(m) for m in mobiles]

        self._k = _Kind(dimension)
        self._Points, self._Strips, self._Arrows = self._k.Points, self._k.Strips, self._k.Arrows
        self._toa_paths: dict[tuple[str, str], str] = {}

        self._lock = threading.RLock()
        self._tls = threading.local()  # Rerun's time cursor is per thread: cache it per thread
        self._closed = False
        self._styled: set[str] = set()
        self._last_point: dict[str, np.ndarray] = {}
        self._truth: dict[str, OrderedDict[int, np.ndarray]] = {}
        self._estimates: OrderedDict[int, tuple[dict[str, np.ndarray], float | None]] = (
            OrderedDict()
        )
        self._latest_estimate: dict[str, np.ndarray] = {}
        self._last_epoch = 0
        self._modes: dict[str, list] = {}
        self._last_status = "ok"
        self._status_values: tuple | None = None
        self._status_logged_epoch: int | None = None
        self._status_suppressed = 0
        self._late: dict[str, list] = {}  # receiver -> [last logged epoch, suppressed count]
        self._late_total = 0
        self._toa_buf: dict[tuple[str, bool], tuple[list[int], list[float], list[float]]] = {}
        self._toa_rows = 0
        self._toa_since = 0.0
        self.counts = {"truth": 0, "toa": 0, "estimate": 0, "command": 0, "event": 0}

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = rr.RecordingStream(
            app_id, recording_id=run_id,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=float(flush_tick_s)),
        )
        self._rec.set_log_time_enabled(False)
        self._rec.send_recording_name(run_id)
        if blueprint is None:
            blueprint = default_blueprint(dimension, mobile_ids)
        self._rec.save(self.path, default_blueprint=blueprint, write_footer=write_footer)

        # Close at interpreter exit if the owner forgot (holds only a weak reference).
        ref = weakref.ref(self)

        def _at_exit() -> None:
            obj = ref()
            if obj is not None:
                obj.close()

        self._atexit = _at_exit
        atexit.register(_at_exit)

        if dimension == 3:
            self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._rec.log(
            "metrics/late_samples",
            rr.SeriesLines(colors=[(214, 39, 40)], names=["late TOA samples (total)"]),
            static=True,
        )
        self._rec.log(
            "metrics/n_toa",
            rr.SeriesLines(colors=[(31, 119, 180)], names=["TOA samples used"]),
            static=True,
        )

    # ------------------------------------------------------------------ internals

    def _vec(self, p) -> np.ndarray:
        a = np.asarray(p, dtype=np.float64).reshape(-1)
        if a.shape[0] < self.dimension:
            raise ValueError(f"expected a {self.dimension}-vector, got {a.tolist()}")
        return a[: self.dimension]

    def _at(self, epoch: int, wall_time: float | None) -> None:
        """Point this thread's time cursor at (epoch, wall_time); cheap when unchanged."""
        tls = self._tls
        epoch = int(epoch)
        if getattr(tls, "epoch", None) != epoch:
            self._rec.set_time("epoch", sequence=epoch)
            tls.epoch = epoch
        wall = getattr(tls, "wall", None)
        if wall_time is None:
            if wall is not None:
                self._rec.disable_timeline("time")
                tls.wall = None
        elif wall_time != wall:
            self._rec.set_time("time", timestamp=float(wall_time))
            tls.wall = wall_time
        if epoch > self._last_epoch:
            self._last_epoch = epoch

    def _style_once(self, path: str, *archetypes) -> None:
        # callers on hot paths test `path not in self._styled` first: building the archetype
        # costs more than logging it
        if path not in self._styled:
            self._styled.add(path)
            self._rec.log(path, *archetypes, static=True)

    def _style_emitter(self, emitter: str) -> None:
        base = world_path(emitter)
        if base + "/truth" in self._styled:
            return
        kind, _, index = emitter.partition("/")
        if kind == "target":
            c_truth, c_est = TARGET_COLOR_TRUTH, TARGET_COLOR_ESTIMATE
            label = "target" if index in ("", "0") else emitter
            err_name = f"{label} error"
        else:
            c_truth, c_est = mobile_colors(int(index))
            label = f"mobile {index}"
            err_name = f"{label} error"
        P, S = self._Points, self._Strips
        self._style_once(
            base + "/truth",
            P.from_fields(colors=[c_truth], radii=[_POINT_TRUTH], labels=[f"{label} (truth)"],
                          show_labels=False),
        )
        self._style_once(
            base + "/estimate",
            P.from_fields(colors=[c_est], radii=[_POINT_ESTIMATE], labels=[f"{label} (estimate)"],
                          show_labels=False),
        )
        self._style_once(
            base + "/truth_trail", S.from_fields(colors=[c_truth], radii=[_LINE_TRUTH])
        )
        self._style_once(
            base + "/estimate_trail", S.from_fields(colors=[c_est], radii=[_LINE_ESTIMATE])
        )
        self._style_once(_error_path(emitter), rr.SeriesLines(colors=[c_est], names=[err_name]))
        if kind == "mobile":
            self._style_once(
                f"metrics/range/{index}",
                rr.SeriesLines(colors=[c_est], names=[f"mobile {index} range (estimated)"]),
            )
            self._style_once(
                f"metrics/range/true/{index}",
                rr.SeriesLines(colors=[c_truth], names=[f"mobile {index} range (true)"]),
            )
            self._style_once(
                base + "/command",
                self._Arrows.from_fields(colors=[c_truth], radii=[_LINE_ESTIMATE]),
            )

    def _trail(self, path: str, point: np.ndarray) -> None:
        prev = self._last_point.get(path)
        self._last_point[path] = point
        self._rec.log(path, self._k.strip(np.stack([point if prev is None else prev, point])))

    def _remember_truth(self, emitter: str, epoch: int, p: np.ndarray) -> None:
        d = self._truth.get(emitter)
        if d is None:
            d = self._truth[emitter] = OrderedDict()
        d[epoch] = p
        while len(d) > self._history:
            d.popitem(last=False)

    def _truth_at(self, emitter: str, epoch: int) -> np.ndarray | None:
        d = self._truth.get(emitter)
        return None if d is None else d.get(epoch)

    def _log_error(self, emitter: str, err: float) -> None:
        self._rec.log(_error_path(emitter), _scalar(err))

    def _log_true_range(self, epoch: int, emitter: str) -> None:
        """True mobile-target range at `epoch`, once both truths are known."""
        target = self._truth_at("target/0", epoch)
        if target is None:
            return
        if emitter.startswith("target/"):
            mobiles = [e for e in self._truth if e.startswith("mobile/")]
        else:
            mobiles = [emitter]
        for m in mobiles:
            pm = self._truth_at(m, epoch)
            if pm is not None:
                k = m.partition("/")[2]
                self._rec.log(f"metrics/range/true/{k}",
                              _scalar(float(np.linalg.norm(pm - target))))

    def _text(self, text: str, level: str) -> None:
        lvl = level.upper()
        if lvl == "WARNING":
            lvl = "WARN"
        self._rec.log("events", rr.TextLog(text, level=lvl))
        self.counts["event"] += 1

    def _flush_toa(self) -> None:
        if not self._toa_rows:
            return
        buf, self._toa_buf, self._toa_rows = self._toa_buf, {}, 0
        for (path, has_wall), (epochs, toas, walls) in buf.items():
            indexes = [rr.TimeColumn("epoch", sequence=np.asarray(epochs, dtype=np.int64))]
            if has_wall:
                indexes.append(rr.TimeColumn("time", timestamp=np.asarray(walls, dtype=np.float64)))
            self._rec.send_columns(
                path, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(toas))
            )

    # ------------------------------------------------------------------ public API

    def log_anchors(self, anchors: dict[str, np.ndarray]) -> None:
        """Static `world/anchors`: positions labelled with their ids ("anchor/3")."""
        with self._lock:
            if self._closed:
                return
            ids = sorted(anchors, key=lambda a: (len(a), a))
            pos = np.stack([self._vec(anchors[a]) for a in ids]) if ids else np.zeros((0, 2))
            self._rec.log(
                "world/anchors",
                self._Points(pos, labels=ids, colors=[ANCHOR_COLOR], radii=[_POINT_ANCHOR],
                             show_labels=True),
                static=True,
            )

    def log_truth(self, epoch: int, emitter: str, position, velocity=None,
                  wall_time: float | None = None) -> None:
        """True position of an emitter ("target/0", "mobile/k") at `epoch`: point + trail.

        Completes the error series of an estimate of that epoch logged before the truth."""
        with self._lock:
            if self._closed:
                return
            p = self._vec(position)
            base = world_path(emitter)
            self._style_emitter(emitter)
            self._at(epoch, wall_time)
            self._rec.log(base + "/truth", self._k.point(p))
            self._trail(base + "/truth_trail", p)
            if self.capture_radius and emitter == "target/0" and self.dimension == 2:
                if "world/target/capture_zone" not in self._styled:
                    self._style_once(
                        "world/target/capture_zone",
                        self._Strips.from_fields(colors=[CAPTURE_COLOR], radii=[_LINE_ESTIMATE]),
                    )
                self._rec.log("world/target/capture_zone",
                              self._k.strip(p + self.capture_radius * _UNIT_CIRCLE))
            self._remember_truth(emitter, int(epoch), p)
            est = self._estimates.get(int(epoch))
            if est is not None and emitter in est[0]:
                # the estimate came first: its error can be computed now
                self._at(epoch, est[1])
                self._log_error(emitter, float(np.linalg.norm(est[0].pop(emitter) - p)))
                self._at(epoch, wall_time)
            self._log_true_range(int(epoch), emitter)
            self.counts["truth"] += 1

    def log_toa(self, epoch: int, receiver: str, emitter: str, toa: float, late: bool = False,
                wall_time: float | None = None) -> None:
        """One TOA sample into `toa/<receiver>/<emitter>` (buffered, written in columns).

        A late sample also bumps `metrics/late_samples` and, rate-limited per receiver, writes
        an `events` line."""
        with self._lock:
            if self._closed:
                return
            path = self._toa_paths.get((receiver, emitter))
            if path is None:
                path = f"toa/{_safe_segment(receiver)}/{_safe_segment(emitter)}"
                self._toa_paths[(receiver, emitter)] = path
                self._style_once(path, rr.SeriesLines(names=[f"{receiver} <- {emitter}"]))
            if self._toa_batch <= 1:
                self._at(epoch, wall_time)
                self._rec.log(path, _scalar(float(toa)))
            else:
                key = (path, wall_time is not None)
                b = self._toa_buf.get(key)
                if b is None:
                    b = self._toa_buf[key] = ([], [], [])
                b[0].append(int(epoch))
                b[1].append(float(toa))
                if wall_time is not None:
                    b[2].append(float(wall_time))
                now = time.monotonic()
                if not self._toa_rows:
                    self._toa_since = now
                self._toa_rows += 1
                if self._toa_rows >= self._toa_batch or now - self._toa_since >= self._toa_flush_s:
                    self._flush_toa()
            self.counts["toa"] += 1
            if late:
                self._late_total += 1
                self._at(epoch, wall_time)
                self._rec.log("metrics/late_samples", _scalar(float(self._late_total)))
                st = self._late.get(receiver)
                if st is None or int(epoch) - st[0] >= self._late_every:
                    more = f" (+{st[1]} more not shown)" if st is not None and st[1] else ""
                    self._text(f"epoch {epoch}: late TOA from {receiver} for {emitter}{more}",
                               "WARN")
                    self._late[receiver] = [int(epoch), 0]
                else:
                    st[1] += 1

    def log_estimate(self, epoch: int, estimate: model.Estimate, truth_target=None,
                     truth_mobiles: dict | None = None, latency_s: float | None = None,
                     wall_time: float | None = None) -> None:
        """Fusion output: target and mobile estimates (points + trails), their errors against
        truth (given, or logged earlier for this epoch, or completed when it arrives), fusion
        latency, solve time, and the status (events line when not "ok")."""
        with self._lock:
            if self._closed:
                return
            epoch = int(epoch)
            self._at(epoch, wall_time)
            pending: dict[str, np.ndarray] = {}
            items = [(estimate.target or "target/0", estimate.position)]
            items += sorted(estimate.mobiles.items())
            truths = dict(truth_mobiles or {})
            if truth_target is not None:
                truths[estimate.target or "target/0"] = truth_target
            for emitter, pos in items:
                p = self._vec(pos)
                base = world_path(emitter)
                self._style_emitter(emitter)
                self._rec.log(base + "/estimate", self._k.point(p))
                self._trail(base + "/estimate_trail", p)
                self._latest_estimate[emitter] = p
                t = truths.get(emitter)
                t = self._vec(t) if t is not None else self._truth_at(emitter, epoch)
                if t is not None:
                    self._log_error(emitter, float(np.linalg.norm(p - t)))
                else:
                    pending[emitter] = p
            if pending:
                self._estimates[epoch] = (pending, wall_time)
                while len(self._estimates) > self._history:
                    self._estimates.popitem(last=False)
            if latency_s is not None:
                if "metrics/latency/fusion" not in self._styled:
                    self._style_once(
                        "metrics/latency/fusion",
                        rr.SeriesLines(colors=[LATENCY_COLOR], names=["fusion latency"]),
                    )
                self._rec.log("metrics/latency/fusion", _scalar(1e3 * float(latency_s)))
            name = _safe_segment(estimate.estimator or "estimator").replace("/", "_")
            spath = f"metrics/solve_time/{name}"
            if spath not in self._styled:
                color = _SOLVE_PALETTE[len([s for s in self._styled
                                            if s.startswith("metrics/solve_time/")])
                                       % len(_SOLVE_PALETTE)]
                self._style_once(spath, rr.SeriesLines(colors=[color], names=[f"solve {name}"]))
            self._rec.log(spath, _scalar(1e3 * float(estimate.solve_s)))
            self._rec.log("metrics/n_toa", _scalar(float(estimate.n_toa)))
            if self.capture_radius is not None and estimate.mobiles:
                # a constant: a sample every 10 epochs draws the same line at a tenth of the cost
                if "metrics/range/capture_radius" not in self._styled:
                    self._style_once(
                        "metrics/range/capture_radius",
                        rr.SeriesLines(colors=[TARGET_COLOR_TRUTH], names=["capture radius"]),
                    )
                    self._rec.log("metrics/range/capture_radius", _scalar(self.capture_radius))
                elif epoch % 10 == 0:
                    self._rec.log("metrics/range/capture_radius", _scalar(self.capture_radius))
            status = (estimate.status, estimate.estimator, int(estimate.iterations),
                      tuple(estimate.missing), estimate.detail)
            if status != self._status_values:  # AnyValues is costly (~150 us): on change only
                self._status_values = status
                self._rec.log(
                    "fusion/status",
                    rr.AnyValues(status=estimate.status, estimator=estimate.estimator,
                                 iterations=int(estimate.iterations),
                                 missing=",".join(estimate.missing), detail=estimate.detail),
                )
            self._status_event(epoch, estimate)
            self.counts["estimate"] += 1

    def _status_event(self, epoch: int, estimate: model.Estimate) -> None:
        status = estimate.status
        changed = status != self._last_status
        if status == "ok":
            if changed:
                self._text(f"epoch {epoch}: status back to ok", "INFO")
        elif (changed or self._status_logged_epoch is None
              or epoch - self._status_logged_epoch >= self._late_every):
            miss = f"; missing {', '.join(estimate.missing)}" if estimate.missing else ""
            why = f"; {estimate.detail}" if estimate.detail else ""
            more = (f" (+{self._status_suppressed} similar epochs not shown)"
                    if self._status_suppressed and not changed else "")
            self._text(f"epoch {epoch}: estimate {status} ({estimate.n_toa} TOAs{miss}{why}){more}",
                       "WARN")
            self._status_logged_epoch = epoch
            self._status_suppressed = 0
        else:
            self._status_suppressed += 1
        self._last_status = status

    def log_command(self, epoch: int, cmd: model.VelocityCommand,
                    wall_time: float | None = None) -> None:
        """Navigator order: an arrow (1 s of travel) from the mobile's latest estimate (else its
        truth), `metrics/range/<k>` (the range estimate), an events line when the mode changes."""
        with self._lock:
            if self._closed:
                return
            k = _mobile_index(cmd.mobile)
            self._style_emitter(cmd.mobile)
            self._at(epoch, wall_time)
            v = self._vec(cmd.velocity)
            origin = self._latest_estimate.get(cmd.mobile)
            if origin is None:
                d = self._truth.get(cmd.mobile)
                origin = next(reversed(d.values())) if d else None
            if origin is not None:
                self._rec.log(f"world/mobile/{k}/command", self._k.arrow(origin, v))
            if cmd.range_estimate is not None and math.isfinite(cmd.range_estimate):
                self._rec.log(f"metrics/range/{k}", _scalar(float(cmd.range_estimate)))
            st = self._modes.get(cmd.mobile)  # [mode, epoch of the last line, switches not shown]
            if st is None:
                self._modes[cmd.mobile] = [cmd.mode, None, 0]
            elif st[0] != cmd.mode:
                if st[1] is None or int(epoch) - st[1] >= self._late_every:
                    more = f" (+{st[2]} switches not shown)" if st[2] else ""
                    self._text(f"epoch {epoch}: {cmd.mobile} switches {st[0]} -> {cmd.mode}{more}",
                               "INFO")
                    st[1], st[2] = int(epoch), 0
                else:
                    st[2] += 1
                st[0] = cmd.mode
            self.counts["command"] += 1

    def log_event(self, text: str, level: str = "INFO", epoch: int | None = None,
                  wall_time: float | None = None) -> None:
        """A line in the `events` log; without an epoch it is stamped with the latest epoch
        seen (0 before any)."""
        with self._lock:
            if self._closed:
                return
            self._at(self._last_epoch if epoch is None else epoch, wall_time)
            self._text(text, level if level.upper() in _LEVELS + ("WARNING",) else "INFO")

    def flush(self, timeout_s: float = 10.0) -> None:
        """Write buffered TOAs and wait (at most timeout_s) until the file sink has the data."""
        with self._lock:
            if self._closed:
                return
            self._flush_toa()
            try:
                self._rec.flush(timeout_sec=timeout_s)
            except Exception:  # noqa: BLE001 - a timeout must not break the caller
                pass

    def close(self) -> None:
        """Flush and close the file (footer included). Idempotent; signal-handler safe."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._flush_toa()
            finally:
                try:
                    self._rec.flush(timeout_sec=10.0)
                except Exception:  # noqa: BLE001
                    pass
                self._rec.disconnect()
                atexit.unregister(self._atexit)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RunRecording:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


# ------------------------------------------------------------------------------ signals


def install_close_on_signal(
    rec: RunRecording,
    signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT),
) -> Callable[[], None]:
    """On SIGTERM/SIGINT close `rec` (so the file is complete), then behave as before: call the
    previous Python handler if there was one (SIGINT's default raises KeyboardInterrupt), else
    raise SystemExit(128 + signum) so `finally` blocks (e.g. closing a Zenoh session) run.

    Must be called from the main thread. Returns a function that restores the old handlers.
    """
    previous: dict[int, object] = {}

    def handler(signum, frame):
        rec.close()
        prev = previous.get(signum)
        if callable(prev):
            prev(signum, frame)
        elif prev == signal.SIG_IGN:
            return
        else:
            raise SystemExit(128 + signum)

    for s in signals:
        previous[s] = signal.getsignal(s)
        signal.signal(s, handler)

    def restore() -> None:
        for s, prev in previous.items():
            signal.signal(s, prev if prev is not None else signal.SIG_DFL)

    return restore


# ------------------------------------------------------------------------------ reading back


def _chunks(path: Path | str):
    from rerun.chunk import RrdReader

    # stream() also reads files without a footer (e.g. written with write_footer=False)
    return RrdReader(str(path)).stream()


def read_entities(path: Path | str, timeline: str = "epoch") -> dict[str, set[int]]:
    """Entity path (no leading "/") -> the set of `timeline` values it has data at.

    Static-only entities (e.g. `world/anchors`) map to an empty set; internal entities
    (`__properties`) are left out. See read_static_entities for the static ones."""
    out: dict[str, set[int]] = {}
    for chunk in _chunks(path):
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        values = out.setdefault(entity, set())
        if chunk.is_static or timeline not in chunk.timeline_names:
            continue
        col = chunk.to_record_batch().column(timeline)
        values.update(int(v) for v in col.to_pylist() if v is not None)
    return out


def read_static_entities(path: Path | str) -> set[str]:
    """Entity paths (no leading "/") that hold static data."""
    return {c.entity_path.lstrip("/") for c in _chunks(path)
            if c.is_static and not c.entity_path.lstrip("/").startswith("__")}


def read_events(path: Path | str) -> list[str]:
    """The lines of the `events` text log, in file order."""
    out: list[str] = []
    for chunk in _chunks(path):
        if chunk.entity_path.lstrip("/") == "events" and not chunk.is_static:
            for row in chunk.to_record_batch().column("TextLog:text").to_pylist():
                out += row or []
    return out


def rerun_executable() -> str:
    """The `rerun` CLI of this environment: next to sys.executable, else on PATH."""
    here = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if here.exists():
        return str(here)
    found = shutil.which("rerun")
    if found is None:
        raise FileNotFoundError("no `rerun` executable next to the interpreter or on PATH")
    return found


def optimize(path: Path | str, timeout_s: float = 300.0) -> None:
    """Compact a closed recording in place with `rerun rrd optimize` (many small chunks ->
    few large ones: a live run's file shrinks ~3x and loads faster). Atomic: the original
    stays if anything fails (RuntimeError with the tool's output)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".optimizing")
    proc = subprocess.run(
        [rerun_executable(), "rrd", "optimize", str(path), "-o", str(tmp)],
        capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL,
    )
    if proc.returncode != 0 or not tmp.exists():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(
            f"rerun rrd optimize {path} failed (exit {proc.returncode}):\n"
            f"{proc.stdout}{proc.stderr}"
        )
    os.replace(tmp, path)


def verify(path: Path | str, timeout_s: float = 60.0) -> None:
    """Run `rerun rrd verify PATH`; raise RuntimeError with its output if it fails."""
    proc = subprocess.run(
        [rerun_executable(), "rrd", "verify", str(path)],
        capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL,
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"rerun rrd verify {path} failed (exit {proc.returncode}):\n{proc.stdout}{proc.stderr}"
        )
