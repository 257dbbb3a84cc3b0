"""`toatrack track LOG --anchors NPZ`: track a recorded flight offline, in one process.

It reads the log (the SD-card event log or the released CSV layout), starts the tracker at
takeoff from a prior-free fix (or at the log's start, or at a given time), runs every TDOA
pair through it, scores the track against the log's truth (the benchmark's protocol,
flight_score.py) and writes `runs/<run>/`: the recording `<run>.rrd`, `summary.png` and
`summary.json` (listed by `toatrack runs`). A bad log or survey is one line on stderr and
exit 2.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .flights import MODES, Flight, FlightError, load_flight

if TYPE_CHECKING:
    from .estimators.tdoa_pairs import Output


def parse_sets(items: list[str]) -> dict[str, Any]:
    """FIELD=VALUE strings (TOML values; a bare word is a string) -> a dict."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: want FIELD=VALUE")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


def load_settings(path: Path | None) -> dict[str, Any]:
    """A settings file (JSON or TOML: tracker field -> value, e.g. a calibration)."""
    if path is None:
        return {}
    try:
        text = Path(path).read_text()
        data = json.loads(text) if str(path).endswith(".json") else tomllib.loads(text)
    except (OSError, ValueError) as exc:
        raise FlightError(f"{path}: not a settings file: {exc}") from None
    if not isinstance(data, dict):
        raise FlightError(f"{path}: a settings file holds one table of tracker fields")
    return {k: v for k, v in data.items() if not k.startswith("_")}


def start_time(flight: Flight, start: str) -> float:
    """"takeoff" (truth above 0.3 m), "log" (the first pair) or seconds of the log."""
    if start == "log":
        return float(flight.pairs.t[0])
    if start == "takeoff":
        if flight.truth is None or flight.truth.takeoff() is None:
            raise FlightError(f"{flight.name}: no truth above 0.3 m: no takeoff to start at "
                              "(use --start log)")
        return float(flight.truth.takeoff())  # type: ignore[arg-type]
    try:
        return float(start)
    except ValueError:
        raise FlightError(f"--start {start!r}: takeoff, log or a time in seconds") from None


def track_flight(flight: Flight, tracker: str = "map", settings: dict | None = None,
                 start: str = "takeoff") -> tuple[Output, dict | None]:
    """(Output, score or None) of one flight; the score needs the truth's takeoff/landing."""
    from .estimators.pair_trackers import make_tracker
    from .estimators.tdoa_pairs import run_flight
    from .flight_score import score

    t0 = start_time(flight, start)
    try:
        trk = make_tracker(tracker, flight.anchors, settings)
    except ValueError as exc:
        raise FlightError(str(exc)) from None
    out = run_flight(trk, flight.pairs, t0)
    sc = None
    if flight.truth is not None and flight.truth.takeoff() is not None:
        to, la = flight.truth.takeoff(), flight.truth.landing()
        assert to is not None and la is not None
        sc = score(flight, out, to, la)
        sc["tracker"] = tracker
        sc["start"] = start
    return out, sc


def add_parser(sub: argparse._SubParsersAction) -> None:
    tr = sub.add_parser("track", help="track a recorded UWB flight (TDOA event log or CSV) "
                                      "offline; recording, summary.png, summary.json")
    tr.add_argument("log", type=Path, help="the flight: an SD-card event log or a CSV")
    tr.add_argument("--anchors", type=Path, required=True, help="the anchor survey (.npz)")
    tr.add_argument("--tracker", default="map", choices=("map", "ekf"),
                    help="map (robust MAP, default) or ekf (TDOA-only CV EKF baseline)")
    tr.add_argument("--settings", type=Path, default=None,
                    help="a JSON/TOML table of tracker settings (e.g. a calibration)")
    tr.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="a tracker setting, e.g. process_noise=2")
    tr.add_argument("--start", default="takeoff",
                    help="takeoff (truth above 0.3 m, default), log, or a time (s)")
    tr.add_argument("--mode", choices=MODES, default=None,
                    help="TDOA2 or TDOA3 (default: detected from the pairs)")
    tr.add_argument("--out", type=Path, default=Path("runs"), help="runs directory")
    tr.add_argument("--run", default=None, help="run id (default: <flight>-<tracker>)")
    tr.add_argument("--no-png", action="store_true", help="no summary.png")
    tr.add_argument("--json", action="store_true", help="print the whole summary")
    tr.set_defaults(func=cmd_track)


def cmd_track(args: argparse.Namespace) -> int:
    from . import flight_recording as fr

    try:
        settings = load_settings(args.settings)
        settings.update(parse_sets(args.set))
        flight = load_flight(args.log, args.anchors, mode=args.mode)
        out, sc = track_flight(flight, args.tracker, settings, args.start)
    except (FlightError, ValueError) as exc:
        print(f"toatrack track: {exc}", file=sys.stderr)
        return 2
    run_id = args.run or re.sub(r"[^A-Za-z0-9-]+", "-", f"{flight.name}-{args.tracker}")[:64]
    folder = args.out / run_id
    folder.mkdir(parents=True, exist_ok=True)
    score = sc or {"flight": flight.name, "mode": flight.mode, "pairs": len(flight.pairs),
                   "tracker": args.tracker, "rejected": out.rejected}
    truth = flight.truth
    text = fr.summary_text(score)
    rrd = fr.write_recording(folder / f"{run_id}.rrd", run_id, flight.anchors, out.t,
                             out.position, out.covariance, truth.t if truth else None,
                             truth.position if truth else None, text)
    if not args.no_png:
        window = (score["takeoff_s"] + 3.0, score["landing_s"]) if sc else None
        fr.summary_png(folder / "summary.png", f"{flight.name}: {args.tracker}",
                       flight.anchors, out.t, out.position, out.covariance,
                       truth.t if truth else None, truth.position if truth else None,
                       window, text)
    summary = fr.catalog_summary(run_id, flight.name, f"pair-{args.tracker}", out.t, score,
                                 rrd.name, {"settings": settings, "source": str(args.log)})
    fr.write_summary(folder, summary)
    if args.json:
        print(json.dumps(fr._json_safe(summary), indent=1))
    else:
        print(text)
    print(f"run {run_id}: {folder}/ (recording {rrd.name}, summary.json"
          f"{', summary.png' if not args.no_png else ''}); open with: rerun {rrd}")
    return 0
