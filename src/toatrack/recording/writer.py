"""`RunRecording`: one run's recording, written to a file and, at the same time, streamed to
a viewer (Rerun's own sinks: a FileSink and a GrpcSink under `set_sinks`).

Every temporal row goes through the column buffer (columns.py), sent every `flush_s`
seconds live, or once at close for an offline run (`offline=True`). Styling (colours, radii,
labels, series names) is logged once per entity as static data. Errors are logged when an
estimate and its truth are both known, whichever came first (scoring.Join).
"""

from __future__ import annotations

import atexit
import math
import time
import weakref
from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import ArrayLike

from .. import messages, model
from ..model import TARGET_ID
from ..scoring import Join, Scored, estimate_parts
from . import layout as L
from .blueprint import default_blueprint
from .closing import install_close_on_signal
from .columns import Archetypes, Columns
from .events import RateLimit, StatusEvents
from .styles import Styler
from .viewer import DEFAULT_VIEWER_PORT, spawn_viewer, viewer_url

_LEVELS = ("TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL")


class RunRecording:
    """One run's Rerun recording: a file sink, plus a live viewer with `view` / `connect`.

    Optional keywords:
      mobiles: mobile indices the default blueprint declares trail overrides for (default 0..7)
      history: epochs of truth/estimates kept to pair them when the other side arrives
      late_event_every: rate limit of the `events` log: at most one line per this many epochs
          per receiver about late samples, per mobile about mode switches, per rejection
          reason, and about a persisting degraded/predicted status
      flush_s, max_rows: rows are sent every flush_s seconds or max_rows rows (live)
      offline: keep every row until close() and send each entity's column once (a whole
          offline run at once: the fewest, largest chunks)
      view: spawn the pinned viewer (on 127.0.0.1:viewer_port, or reuse the one there) and
          stream to it while the file is written; connect: stream to a running viewer at
          this URL (rerun+http://HOST:PORT/proxy)
      info: run facts kept in the file for summaries rebuilt from it (recorder/run)
      keep_messages: log truth and estimates also as messages in full precision
          (recorder/messages/<kind>), what a summary rebuilt from the file reads
      segment: this file's segment state (services.recorder.SegmentState fields, at
          recorder/counters), for a writer that is not the recorder service
      write_footer: passed to the FileSink (footer = chunk manifest, kept in memory)
      blueprint: a blueprint to use instead of default_blueprint(...)
      flush_tick_s: Rerun's batcher tick for the few direct `log` calls (static styling)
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
        late_event_every: int = 10,
        flush_s: float = 1.0,
        max_rows: float = 8192,
        offline: bool = False,
        view: bool = False,
        viewer_port: int = DEFAULT_VIEWER_PORT,
        connect: str | None = None,
        info: dict | None = None,
        keep_messages: bool = True,
        segment: dict | None = None,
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
        self._late_every = max(1, int(late_event_every))
        if mobiles is None:
            mobile_ids: list[int] = list(range(8))
        elif isinstance(mobiles, int):
            mobile_ids = list(range(mobiles))
        else:
            mobile_ids = [int(m) for m in mobiles]

        self._keep_messages = bool(keep_messages)
        self._arch = Archetypes(dimension)
        self._join = Join(history=max(1, int(history)))
        self._est_wall: OrderedDict[int, float | None] = OrderedDict()
        self._history = max(1, int(history))
        self._closed = False
        self._toa_paths: dict[tuple[str, str], str] = {}
        self._last_point: dict[str, np.ndarray] = {}
        self._latest_estimate: dict[str, np.ndarray] = {}
        self._last_epoch = 0
        self._modes: dict[str, str] = {}
        self._limit = RateLimit(self._late_every)
        self._status = StatusEvents(self._late_every)
        self._status_values: tuple | None = None
        self._late_total = 0
        self.counts = {"truth": 0, "toa": 0, "estimate": 0, "command": 0, "event": 0}

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = rr.RecordingStream(
            app_id, recording_id=run_id,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=float(flush_tick_s)),
        )
        self._rec.set_log_time_enabled(False)
        self._styler = Styler(self._rec, self._arch, dimension)
        self._styled = self._styler.styled  # the paths styled so far (a shared set)
        if blueprint is None:
            blueprint = default_blueprint(dimension, mobile_ids)
        sinks: list = [rr.FileSink(str(self.path), write_footer=write_footer)]
        self.viewer_pid: int | None = None
        urls: list[str] = []
        if view:
            self.viewer_pid, url = spawn_viewer(viewer_port)
            urls.append(url)
        if connect and connect not in urls:
            urls.append(connect)
        sinks += [rr.GrpcSink(u) for u in urls]
        self.viewer_urls = urls
        self._rec.set_sinks(*sinks, default_blueprint=blueprint)
        self._rec.send_recording_name(run_id)
        inf = math.inf
        self._cols = Columns(self._rec, dimension, inf if offline else flush_s,
                             inf if offline else max_rows)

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
        self._rec.log(L.LATE, rr.SeriesLines(colors=[L.LATE_COLOR],
                                             names=["late TOA samples (total)"]), static=True)
        self._rec.log(L.N_TOA, rr.SeriesLines(colors=[L.N_TOA_COLOR],
                                              names=["TOA samples used"]), static=True)
        if info is not None:
            self._rec.log(L.RUN_INFO, rr.AnyValues(msgpack=[messages.pack(info)]), static=True)
        if segment is not None:
            self.log_blob(L.COUNTERS, int(segment.get("start_epoch", 0) or 0), segment)

    # ------------------------------------------------------------------ internals

    def _vec(self, p: ArrayLike) -> np.ndarray:
        a = np.asarray(p, dtype=np.float64).reshape(-1)
        if a.shape[0] < self.dimension:
            raise ValueError(f"expected a {self.dimension}-vector, got {a.tolist()}")
        return a[: self.dimension]

    def _row(self, path: str, kind: str, epoch: int, wall: float | None, value: Any) -> None:
        if epoch > self._last_epoch:
            self._last_epoch = epoch
        self._cols.add(path, kind, epoch, wall, value)

    def _scalar(self, path: str, epoch: int, wall: float | None, x: float) -> None:
        self._row(path, "scalar", epoch, wall, float(x))

    def _trail(self, path: str, epoch: int, wall: float | None, point: np.ndarray) -> None:
        prev = self._last_point.get(path)
        self._last_point[path] = point
        self._row(path, "strip", epoch, wall, np.stack([point if prev is None else prev, point]))

    def _log_scored(self, s: Scored, wall: float | None) -> None:
        self._scalar(L.error_path(s.emitter), s.epoch, wall, s.error_m)
        if s.sigma_m is not None or s.sdp_error_m is not None or s.nees is not None:
            self._styler.extras(s.emitter)
        if s.sigma_m is not None:
            self._scalar(L.bound_path(s.emitter), s.epoch, wall, L.COVARIANCE_SIGMAS * s.sigma_m)
        if s.sdp_error_m is not None:
            self._scalar(L.sdp_error_path(s.emitter), s.epoch, wall, s.sdp_error_m)
        if s.nees is not None:
            self._scalar(L.nees_path(s.emitter), s.epoch, wall, s.nees)

    def _log_true_range(self, epoch: int, emitter: str, wall: float | None) -> None:
        """True mobile-target range at `epoch`, once both truths are known."""
        target = self._join.truth_at(TARGET_ID, epoch)
        if target is None:
            return
        if emitter.startswith("target/"):
            mobiles = [e for e in self._join.truths if e.startswith("mobile/")]
        else:
            mobiles = [emitter]
        for m in mobiles:
            pm = self._join.truth_at(m, epoch)
            if pm is not None:
                self._scalar(L.true_range_path(L.mobile_index(m)), epoch, wall,
                             float(np.linalg.norm(pm - target)))

    def _text(self, epoch: int, wall: float | None, text: str, level: str) -> None:
        lvl = level.upper()
        if lvl == "WARNING":
            lvl = "WARN"
        self._row(L.EVENTS, "text", epoch, wall, (text, lvl))
        self.counts["event"] += 1

    def _covariance(self, base: str, epoch: int, wall: float | None, center: ArrayLike,
                    cov: ArrayLike) -> None:
        if self.dimension == 3:
            e = L.ellipsoid(cov)
            if e is not None:
                self._row(base + "/covariance", "ellipsoid", epoch, wall, (center, e[0], e[1]))
        else:
            strip = L.ellipse(center, cov)
            if strip is not None:
                self._row(base + "/covariance", "strip", epoch, wall, strip)

    # ------------------------------------------------------------------ public API

    def log_anchors(self, anchors: dict[str, np.ndarray]) -> None:
        """Static `world/anchors`: positions labelled with their ids ("anchor/3")."""
        if self._closed:
            return
        ids = sorted(anchors, key=lambda a: (len(a), a))
        pos = np.stack([self._vec(anchors[a]) for a in ids]) if ids else np.zeros((0, 2))
        self._rec.log(L.ANCHORS, self._arch.Points(
            pos, labels=ids, colors=[L.ANCHOR_COLOR], radii=[L.POINT_ANCHOR], show_labels=True),
            static=True)

    def log_blob(self, path: str, epoch: int, obj: Any, wall_time: float | None = None) -> None:
        """A msgpack-packed object (or bytes) at `path` (the recorder/** data)."""
        if self._closed:
            return
        data = obj if isinstance(obj, bytes) else messages.pack(obj)
        self._row(path, "blob", int(epoch), wall_time, data)

    def log_message(self, msg: messages.Message, payload: bytes | None = None,
                    wall_time: float | None = None) -> None:
        """The message itself, in full precision, at recorder/messages/<kind>: what a
        summary rebuilt from the file reads (services/recorder/rebuild.py)."""
        self.log_blob(f"{L.MESSAGES}/{msg.kind}", msg.epoch,
                      payload if payload is not None else messages.encode(msg), wall_time)

    def log_truth(self, epoch: int, emitter: str, position: ArrayLike,
                  velocity: ArrayLike | None = None, wall_time: float | None = None,
                  message: messages.Emission | None = None) -> None:
        """True position of an emitter ("target/0", "mobile/k") at `epoch`: point + trail.

        Completes the error series of an estimate of that epoch logged before the truth.
        `message`: the Emission received (else one is made of the arguments)."""
        if self._closed:
            return
        epoch = int(epoch)
        p = self._vec(position)
        if self._keep_messages:
            if message is None:
                v = np.zeros(self.dimension) if velocity is None else self._vec(velocity)
                message = messages.Emission(run=self.run_id, epoch=epoch, emitter=emitter,
                                            t_emit=0.0, position=p.tolist(), velocity=v.tolist(),
                                            sent=wall_time or time.time())
            self.log_message(message, wall_time=wall_time)
        base = L.world_path(emitter)
        self._styler.emitter(emitter)
        self._row(base + "/truth", "point", epoch, wall_time, p)
        self._trail(base + "/truth_trail", epoch, wall_time, p)
        if self.capture_radius and emitter == TARGET_ID and self.dimension == 2:
            if L.CAPTURE_ZONE not in self._styled:
                self._styler.once(L.CAPTURE_ZONE, self._arch.Strips.from_fields(
                    colors=[L.CAPTURE_COLOR], radii=[L.LINE_ESTIMATE]))
            self._row(L.CAPTURE_ZONE, "strip", epoch, wall_time,
                      p + self.capture_radius * L.UNIT_CIRCLE)
        for s in self._join.truth(epoch, emitter, p):
            # the estimate came first: its error is known now
            self._log_scored(s, self._est_wall.get(epoch, wall_time))
        self._log_true_range(epoch, emitter, wall_time)
        self.counts["truth"] += 1

    def log_toa(self, epoch: int, receiver: str, emitter: str, toa: float, late: bool = False,
                wall_time: float | None = None) -> None:
        """One TOA sample into `toa/<receiver>/<emitter>`.

        A late sample also bumps `metrics/late_samples` and, rate-limited per receiver, writes
        an `events` line."""
        if self._closed:
            return
        epoch = int(epoch)
        path = self._toa_paths.get((receiver, emitter))
        if path is None:
            path = self._toa_paths[(receiver, emitter)] = L.toa_path(receiver, emitter)
        if path not in self._styled:
            self._styler.once(path, rr.SeriesLines(names=[f"{receiver} <- {emitter}"]))
        self._scalar(path, epoch, wall_time, toa)
        self.counts["toa"] += 1
        if late:
            self._late_total += 1
            self._scalar(L.LATE, epoch, wall_time, self._late_total)
            ok, hidden = self._limit.allow("late " + receiver, epoch)
            if ok:
                more = f" (+{hidden} more not shown)" if hidden else ""
                self._text(epoch, wall_time,
                           f"epoch {epoch}: late TOA from {receiver} for {emitter}{more}", "WARN")

    def log_estimate(self, epoch: int, estimate: model.Estimate,
                     truth_target: ArrayLike | None = None, truth_mobiles: dict | None = None,
                     latency_s: float | None = None, wall_time: float | None = None,
                     message: messages.EstimateMsg | None = None) -> None:
        """Fusion output: target and mobile estimates (points + trails, covariance ellipses,
        SDP fixes), their errors against truth (given, or logged earlier for this epoch, or
        completed when it arrives), fusion latency, solve time, rejected TOAs and the status
        (an events line when not "ok"). `message`: the EstimateMsg received (else one is
        made of the arguments)."""
        if self._closed:
            return
        epoch = int(epoch)
        if self._keep_messages:
            if message is None:
                message = messages.EstimateMsg.from_estimate(
                    self.run_id, estimate, 0.0 if latency_s is None else float(latency_s),
                    sent=wall_time or time.time())
            self.log_message(message, wall_time=wall_time)
        w = wall_time
        target = estimate.target or TARGET_ID
        given = dict(truth_mobiles or {})
        if truth_target is not None:
            given[target] = truth_target
        for emitter, t in given.items():  # known truths join like logged ones
            self._join.truth(epoch, emitter, self._vec(t))
        for emitter, pos, cov, sdp in estimate_parts(estimate):
            p = self._vec(pos)
            base = L.world_path(emitter)
            self._styler.emitter(emitter)
            self._row(base + "/estimate", "point", epoch, w, p)
            self._trail(base + "/estimate_trail", epoch, w, p)
            self._latest_estimate[emitter] = p
            if cov is not None or sdp is not None:
                self._styler.extras(emitter)
            if cov is not None:
                self._covariance(base, epoch, w, p, cov)
            if sdp is not None:
                self._row(base + "/sdp", "point", epoch, w, self._vec(sdp))
        self._est_wall[epoch] = w
        while len(self._est_wall) > self._history:
            self._est_wall.popitem(last=False)
        for s in self._join.estimate(epoch, estimate):
            self._log_scored(s, w)
        if latency_s is not None:
            self._styler.series(L.LATENCY, L.LATENCY_COLOR, "fusion latency")
            self._scalar(L.LATENCY, epoch, w, 1e3 * float(latency_s))
        spath = L.solve_path(estimate.estimator)
        if spath not in self._styled:
            n = len([s for s in self._styled if s.startswith("metrics/solve_time/")])
            self._styler.series(spath, L.SOLVE_PALETTE[n % len(L.SOLVE_PALETTE)],
                               "solve " + spath.rsplit("/", 1)[1])
        self._scalar(spath, epoch, w, 1e3 * float(estimate.solve_s))
        self._scalar(L.N_TOA, epoch, w, float(estimate.n_toa))
        self._log_rejected(epoch, w, estimate.rejected)
        if self.capture_radius is not None and estimate.mobiles:
            self._styler.series(L.CAPTURE_RADIUS, L.TARGET_COLOR_TRUTH, "capture radius")
            self._scalar(L.CAPTURE_RADIUS, epoch, w, self.capture_radius)
        status = (estimate.status, estimate.estimator, int(estimate.iterations),
                  ",".join(estimate.missing), estimate.detail or "")
        if status != self._status_values:  # on change only
            self._status_values = status
            self._row(L.STATUS, "any", epoch, w, dict(zip(
                ("status", "estimator", "iterations", "missing", "detail"), status,
                strict=True)))
        line = self._status.line(epoch, estimate)
        if line is not None:
            self._text(epoch, w, *line)
        self.counts["estimate"] += 1

    def _log_rejected(self, epoch: int, wall: float | None, rejected: dict[str, int]) -> None:
        if not rejected:
            return
        for why, n in sorted(rejected.items()):
            path = L.rejected_path(why)
            if path not in self._styled:
                i = len([s for s in self._styled if s.startswith("metrics/rejected/")])
                self._styler.series(path, L.REJECT_PALETTE[i % len(L.REJECT_PALETTE)],
                                   f"rejected: {why}")
            self._scalar(path, epoch, wall, float(n))
            ok, hidden = self._limit.allow("rejected " + why, epoch)
            if ok and n:
                more = f" (+{hidden} more epochs not shown)" if hidden else ""
                self._text(epoch, wall, f"epoch {epoch}: {n} TOA(s) rejected: {why}{more}",
                           "WARN")

    def log_command(self, epoch: int, cmd: model.VelocityCommand,
                    wall_time: float | None = None) -> None:
        """Navigator order: an arrow (1 s of travel) from the mobile's latest estimate (else its
        truth), `metrics/range/<k>` (the range estimate), an events line when the mode changes."""
        if self._closed:
            return
        epoch = int(epoch)
        k = L.mobile_index(cmd.mobile)
        self._styler.emitter(cmd.mobile)
        v = self._vec(cmd.velocity)
        origin = self._latest_estimate.get(cmd.mobile)
        if origin is None:
            origin = self._join.latest_truth(cmd.mobile)
        if origin is not None:
            self._row(f"world/mobile/{k}/command", "arrow", epoch, wall_time, (origin, v))
        if cmd.range_estimate is not None and math.isfinite(cmd.range_estimate):
            self._scalar(L.range_path(k), epoch, wall_time, cmd.range_estimate)
        last = self._modes.get(cmd.mobile)
        self._modes[cmd.mobile] = cmd.mode
        if last is not None and last != cmd.mode:
            ok, hidden = self._limit.allow("mode " + cmd.mobile, epoch)
            if ok:
                more = f" (+{hidden} switches not shown)" if hidden else ""
                self._text(epoch, wall_time,
                           f"epoch {epoch}: {cmd.mobile} switches {last} -> {cmd.mode}{more}",
                           "INFO")
        self.counts["command"] += 1

    def log_event(self, text: str, level: str = "INFO", epoch: int | None = None,
                  wall_time: float | None = None) -> None:
        """A line in the `events` log; without an epoch it is stamped with the latest epoch
        seen (0 before any)."""
        if self._closed:
            return
        self._text(self._last_epoch if epoch is None else int(epoch), wall_time, text,
                   level if level.upper() in _LEVELS + ("WARNING",) else "INFO")

    @property
    def last_epoch(self) -> int:
        return self._last_epoch

    def tick(self) -> None:
        """Send the pending rows if the oldest is `flush_s` old (call it when idle)."""
        if not self._closed:
            self._cols.tick()

    def flush(self, timeout_s: float = 10.0) -> None:
        """Send pending rows and wait (at most timeout_s) until the sinks have the data."""
        if self._closed:
            return
        self._cols.flush()
        try:
            self._rec.flush(timeout_sec=timeout_s)
        except Exception:  # noqa: BLE001 - a timeout must not break the caller
            pass

    def close(self, stop: dict | None = None, timeout_s: float = 10.0) -> None:
        """Send pending rows (and `stop`, why this file ends, at recorder/stop), flush and
        close the sinks (the file's footer included). Idempotent; signal-handler safe."""
        if self._closed:
            return
        self._closed = True
        try:
            if stop is not None:
                self._cols.add(L.STOP, "blob", self._last_epoch, None, messages.pack(stop))
            self._cols.flush()
        finally:
            try:
                self._rec.flush(timeout_sec=timeout_s)
            except Exception:  # noqa: BLE001
                pass
            self._rec.disconnect()
            atexit.unregister(self._atexit)

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def rows_sent(self) -> int:
        return self._cols.sent_rows

    @property
    def chunks_sent(self) -> int:
        """send_columns calls so far: about the chunks the footer will list."""
        return self._cols.sent_calls

    def __enter__(self) -> RunRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["DEFAULT_VIEWER_PORT", "RunRecording", "install_close_on_signal", "spawn_viewer",
           "viewer_url"]
