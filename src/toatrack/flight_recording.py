"""What a tracked flight leaves: the Rerun recording, `summary.png` and `summary.json`.

The same writer serves `toatrack track` (offline) and the recorder of a replayed flight:
it takes arrays (the track's times, positions and covariances; the truth; the anchors).

Recording layout (timeline `time`, seconds of the flight log's clock):
  world/anchors            Points3D, static, labelled with their ids
  world/truth              Points3D over time (the tag), world/truth/path the whole path
  world/estimate           Points3D over time, world/estimate/path the whole track
  errors/3d, errors/x|y|z  Scalars: the estimate's error (m)
  errors/2sigma            Scalars: 2 sqrt(trace of the position covariance) (m)
  summary                  TextDocument, static: the figures of summary.json
`summary.json` is in the shape `toatrack runs` reads (run, scenario, fusion.estimator,
epochs / epochs_estimated: 0.1 s output ticks of the scored window and those with an
estimate, target_rmse_m) plus a `flight` block with every figure of the score.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

RATE_HZ = 50.0  # rows per second written to the recording (the track has one per pair)


def decimate(t: np.ndarray, rate: float = RATE_HZ) -> np.ndarray:
    """Indices of t (sorted) at most `rate` per second."""
    if len(t) == 0:
        return np.zeros(0, int)
    grid = np.arange(t[0], t[-1] + 1e-9, 1.0 / rate)
    return np.unique(np.clip(np.searchsorted(t, grid), 0, len(t) - 1))


def _blueprint() -> Any:  # a rerun Blueprint
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="Flight: anchors, truth, estimate"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="errors", name="Position error (m)",
                                   contents=["errors/3d", "errors/2sigma"]),
                rrb.TimeSeriesView(origin="errors", name="Error per axis (m)",
                                   contents=["errors/x", "errors/y", "errors/z"]),
                rrb.TextDocumentView(origin="summary", name="Summary"),
                row_shares=[3, 3, 2]),
            column_shares=[3, 2]),
        rrb.TimePanel(timeline="time", state="collapsed", play_state="following"),
        collapse_panels=True)


def write_recording(path: str | Path, run_id: str, anchors: np.ndarray, t: np.ndarray,
                    position: np.ndarray, covariance: np.ndarray | None,
                    truth_t: np.ndarray | None, truth_position: np.ndarray | None,
                    summary_text: str = "") -> Path:
    """The .rrd of one tracked flight (module docstring), written whole with
    send_columns."""
    import rerun as rr

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("toatrack", recording_id=run_id)
    rec.set_sinks(rr.FileSink(str(p)), default_blueprint=_blueprint())
    rec.send_recording_name(run_id)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("world/anchors", rr.Points3D(anchors, radii=0.08, colors=[[230, 160, 30]],
                                         labels=[f"anchor/{i}" for i in range(len(anchors))],
                                         show_labels=True), static=True)
    i = decimate(t)
    time_col = [rr.TimeColumn("time", duration=np.asarray(t)[i])]
    if len(i):
        rec.log("world/estimate/path", rr.LineStrips3D([position[i]], colors=[[40, 120, 230]],
                                                       radii=0.01), static=True)
        rec.send_columns("world/estimate", indexes=time_col, columns=rr.Points3D.columns(
            positions=position[i].astype(np.float32)))
        rec.log("world/estimate", rr.Points3D.from_fields(colors=[[40, 120, 230]],
                                                          radii=0.05), static=True)
    if truth_t is not None and truth_position is not None and len(truth_t):
        j = decimate(truth_t)
        rec.log("world/truth/path", rr.LineStrips3D([truth_position[j]], colors=[[30, 170, 60]],
                                                    radii=0.01), static=True)
        rec.send_columns("world/truth", indexes=[rr.TimeColumn("time", duration=truth_t[j])],
                         columns=rr.Points3D.columns(positions=truth_position[j].astype(
                             np.float32)))
        rec.log("world/truth", rr.Points3D.from_fields(colors=[[30, 170, 60]], radii=0.05),
                static=True)
        if len(i):
            e = position[i] - np.stack([np.interp(t[i], truth_t, truth_position[:, k])
                                        for k in range(3)], 1)
            series = {"errors/3d": np.linalg.norm(e, axis=1), "errors/x": e[:, 0],
                      "errors/y": e[:, 1], "errors/z": e[:, 2]}
            colors = {"errors/3d": [200, 40, 40], "errors/x": [230, 120, 30],
                      "errors/y": [40, 160, 70], "errors/z": [40, 90, 220]}
            for name, v in series.items():
                rec.log(name, rr.SeriesLines(colors=[colors[name]], names=[name[7:]]),
                        static=True)
                rec.send_columns(name, indexes=time_col, columns=rr.Scalars.columns(scalars=v))
    if covariance is not None and len(i):
        bound = 2.0 * np.sqrt(np.maximum(np.trace(covariance[i], axis1=1, axis2=2), 0.0))
        rec.log("errors/2sigma", rr.SeriesLines(colors=[[150, 150, 150]], names=["2 sigma"]),
                static=True)
        rec.send_columns("errors/2sigma", indexes=time_col,
                         columns=rr.Scalars.columns(scalars=bound))
    if summary_text:
        rec.log("summary", rr.TextDocument(summary_text, media_type="text/markdown"),
                static=True)
    rec.flush()
    rr.disconnect(rec)
    return p


def summary_png(path: str | Path, title: str, anchors: np.ndarray, t: np.ndarray,
                position: np.ndarray, covariance: np.ndarray | None,
                truth_t: np.ndarray | None, truth_position: np.ndarray | None,
                window: tuple[float, float] | None = None, text: str = "") -> Path:
    """A one-page figure: top view, height over time, error over time (scored window
    shaded), the figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    top, zax, eax, tax = ax[0, 0], ax[0, 1], ax[1, 0], ax[1, 1]
    top.scatter(anchors[:, 0], anchors[:, 1], marker="^", s=60, c="tab:orange", label="anchors")
    for k, a in enumerate(anchors):
        top.annotate(str(k), a[:2], textcoords="offset points", xytext=(4, 4))
    have_truth = truth_t is not None and truth_position is not None and len(truth_t) > 0
    if have_truth:
        assert truth_t is not None and truth_position is not None
        top.plot(truth_position[:, 0], truth_position[:, 1], c="tab:green", lw=1, label="truth")
        zax.plot(truth_t, truth_position[:, 2], c="tab:green", lw=1, label="truth")
    top.plot(position[:, 0], position[:, 1], c="tab:blue", lw=0.6, alpha=0.8, label="estimate")
    top.set_aspect("equal")
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.legend(loc="upper right", fontsize=8)
    zax.plot(t, position[:, 2], c="tab:blue", lw=0.6, label="estimate")
    zax.set_xlabel("time (s)")
    zax.set_ylabel("z (m)")
    zax.legend(fontsize=8)
    if have_truth and len(t):
        assert truth_t is not None and truth_position is not None
        e = position - np.stack([np.interp(t, truth_t, truth_position[:, k])
                                 for k in range(3)], 1)
        eax.plot(t, np.linalg.norm(e, axis=1), c="tab:red", lw=0.6, label="3-D error")
        if covariance is not None:
            eax.plot(t, 2 * np.sqrt(np.maximum(np.trace(covariance, axis1=1, axis2=2), 0)),
                     c="gray", lw=0.6, label="2 sigma")
        if window is not None:
            eax.axvspan(*window, color="tab:green", alpha=0.08, label="scored")
        eax.set_ylim(0, min(2.0, max(0.5, float(np.percentile(np.linalg.norm(e, axis=1), 99))
                                     * 1.3)))
    eax.set_xlabel("time (s)")
    eax.set_ylabel("error (m)")
    eax.legend(fontsize=8)
    tax.axis("off")
    tax.text(0.0, 1.0, text, va="top", family="monospace", fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(p, dpi=90)
    plt.close(fig)
    return p


def _fmt(v: object) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def summary_text(s: dict) -> str:
    """The score as a few lines (the figure's text box, the recording's document)."""
    lines = [f"flight {s.get('flight')} ({s.get('mode')}), {s.get('pairs')} pairs at "
             f"{_fmt(s.get('rate_hz'))} /s",
             f"tracker {s.get('tracker')}",
             f"scored {_fmt(s.get('scored_s'))} s from takeoff + 3 s to landing",
             f"RMSE {_fmt(s.get('rmse'))} m  p95 {_fmt(s.get('p95'))} m",
             f"x {_fmt(s.get('rmse_x'))}  y {_fmt(s.get('rmse_y'))}  z {_fmt(s.get('rmse_z'))} m",
             f"NEES {_fmt(s.get('nees'))} (95 % band "
             f"{', '.join(_fmt(v) for v in s.get('nees_band') or [])})",
             f"acquired {_fmt(s.get('acquisition_s'))} s after takeoff; diverged "
             f"{s.get('diverged')}",
             f"rejected {s.get('rejected')}; restarts {s.get('restarts')}",
             f"{_fmt(s.get('cpu_us_per_pair'))} us CPU per pair, "
             f"{_fmt(s.get('realtime_factor'))}x real time"]
    return "\n".join(lines)


def catalog_summary(run_id: str, flight: str, tracker: str, t: np.ndarray,
                    score: dict, rrd: str, extra: dict | None = None) -> dict:
    """summary.json in the shape `toatrack runs` lists (module docstring)."""
    t0, t1 = score.get("takeoff_s", 0.0) + 3.0, score.get("landing_s", 0.0)
    ticks = np.arange(t0, t1, 0.1) if t1 > t0 else np.zeros(0)
    have = 0
    if len(t) and len(ticks):
        k = np.searchsorted(t, ticks)
        have = int(np.sum((k > 0) & (ticks >= t[0])))
    out = {"run": run_id, "scenario": f"flight {flight}", "fusion": {"estimator": tracker},
           "epochs": int(len(ticks)), "epochs_estimated": have, "epochs_truth": int(len(ticks)),
           "target_rmse_m": score.get("rmse"), "rrd": rrd, "flight": score}
    out.update(extra or {})
    return out


def write_summary(folder: Path, summary: dict) -> Path:
    p = Path(folder) / "summary.json"
    p.write_text(json.dumps(_json_safe(summary), indent=1, allow_nan=False))
    return p


def _json_safe(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _json_safe(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_json_safe(v) for v in o]
    if isinstance(o, np.generic):
        return _json_safe(o.item())
    return o
