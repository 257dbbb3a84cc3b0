"""The `toatrack` command: offline studies (simulate, sweep) and the distributed system
(launch, and one sub-command per service). Contracts: design.md §6."""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .scenario import Scenario
    from .simulator import RunTrace

# the services' sub-commands (services/__init__.py has the same list; it imports Zenoh,
# which the offline commands do not need)
SERVICES = ("router", "target", "anchor", "mobile", "fusion", "navigator", "recorder")


def main(argv: list[str] | None = None) -> int:
    from .scenario import ScenarioError

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv and argv[0] in SERVICES:
            module = importlib.import_module(f"toatrack.services.{argv[0]}.__main__")
            return int(module.main(argv[1:]) or 0)
        if argv and argv[0] == "launch":
            from . import launch

            return int(launch.main(argv[1:]) or 0)
        if argv and argv[0] == "scenes":
            from . import scenes

            return int(scenes.main(argv[1:]) or 0)
        if argv and argv[0] == "cert":
            from . import security

            return security.cert_main(argv[1:])
        if argv and argv[0] == "replay":  # a recorded flight over Zenoh (issue 16)
            from .services.replay.__main__ import main as replay

            return int(replay(argv[1:]) or 0)
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        print(f"toatrack: bad scenario: {exc}", file=sys.stderr)
        return 2


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def viewer_url_arg(text: str) -> str:
    """A viewer's gRPC URL, checked up front (Rerun's own rule)."""
    if not text.startswith(("rerun://", "rerun+http://", "rerun+https://")) or \
            not text.rstrip("/").endswith("/proxy"):
        raise argparse.ArgumentTypeError(
            f"not a viewer URL: {text!r} (rerun+http://HOST:PORT/proxy)")
    return text


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="toatrack", description=__doc__)
    p.add_argument("--version", action="version", version=f"toatrack {__version__}")
    sub = p.add_subparsers(metavar="COMMAND")

    def common(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("scenario", help="scenario file or bundled name (example1 .. example5)")
        sp.add_argument("--estimators", default=None,
                        help="comma-separated registry names (default: the default study, "
                             "see `toatrack estimators`)")
        sp.add_argument("--runs", type=_positive, default=20,
                        help="Monte Carlo runs (default 20)")
        sp.add_argument("--seed", type=int, default=None,
                        help="first seed; run r uses seed+r (default: the scenario's)")
        sp.add_argument("--epochs", type=_positive, default=None,
                        help="override the epoch count")
        sp.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a scenario field, e.g. noise.multipath_db=14")
        sp.add_argument("--workers", type=int, default=None,
                        help="processes for the Monte Carlo runs (default: all cores, "
                             "at most 8)")
        sp.add_argument("--json", type=Path, default=None, help="write metrics JSON here")
        sp.add_argument("--plot", type=Path, default=None, help="write a PNG figure here")

    s = sub.add_parser("simulate", help="offline closed loop, Monte Carlo")
    common(s)
    s.add_argument("--rrd", type=Path, default=None,
                   help="write a Rerun recording of run 0 (of --rrd-estimator) here")
    s.add_argument("--rrd-estimator", default=None,
                   help="estimator recorded by --rrd (default: the first of --estimators)")
    s.add_argument("--view", action="store_true",
                   help="with --rrd: also stream the recording to the pinned viewer (spawned "
                        "on 127.0.0.1:--viewer-port, or the one already listening there)")
    s.add_argument("--viewer-port", type=int, default=9876,
                   help="the viewer's port for --view (default 9876, Rerun's)")
    s.add_argument("--connect", metavar="URL", default=None, type=viewer_url_arg,
                   help="with --rrd: also stream it to a running viewer, e.g. "
                        "rerun+http://127.0.0.1:9876/proxy")
    s.set_defaults(func=cmd_simulate)

    sm = sub.add_parser("summarize", help="rebuild summary.json (and summary.png) from a "
                                          "recording alone, repairing it first")
    sm.add_argument("path", type=Path, help="a run directory or its .rrd (every segment)")
    sm.add_argument("--no-write", dest="write", action="store_false",
                    help="only print; write neither summary.json nor summary.png")
    sm.add_argument("--no-png", dest="png", action="store_false", help="no summary.png")
    sm.add_argument("--json", action="store_true", help="print the whole summary")
    sm.set_defaults(func=cmd_summarize)

    w = sub.add_parser("sweep", help="RMSE against one scenario parameter (Fig. 5)")
    common(w)
    w.add_argument("--param", default="noise.multipath_db", help="scenario field to sweep")
    w.add_argument("--values", default="10,14,18,22,26,30", help="comma-separated values")
    w.set_defaults(func=cmd_sweep)

    ls = sub.add_parser("scenarios", help="list the bundled scenarios")
    ls.set_defaults(func=cmd_scenarios)

    le = sub.add_parser("estimators", help="list the registered estimators")
    le.set_defaults(func=cmd_estimators)

    from .flight_cli import add_parser as add_track  # recorded flights (issue 16)

    add_track(sub)

    # the catalogue of past runs (catalog.py): reads what `toatrack launch` writes
    lr = sub.add_parser("runs", help="list past runs: id, date, scenario, estimator, epochs, "
                                     "target RMSE, capture epoch, status")
    lr.add_argument("dir", nargs="?", type=Path, default=Path("runs"),
                    help="the runs directory (launch's --out; default runs)")
    lr.set_defaults(func=cmd_runs)
    sh = sub.add_parser("show", help="print a past run's summary and open its recording in "
                                     "the viewer")
    sh.add_argument("run", help="a run id (in --dir) or a run directory")
    sh.add_argument("--dir", type=Path, default=Path("runs"),
                    help="the runs directory (default runs)")
    sh.add_argument("--no-viewer", action="store_true", help="only print the summary")
    sh.set_defaults(func=cmd_show)

    sub.add_parser("scenes", help="generated scenes: list the families, or write one as a "
                   "TOML file (see `toatrack scenes -h`)", add_help=False)
    # secure runs' certificates (security.py, the ops branch; parsed there: cryptography
    # is imported only for it)
    sub.add_parser("cert", help="issue a certificate for a secure run: `toatrack cert "
                                "observer RUN_DIR` (read-only: estimates, commands, health)",
                   add_help=False)
    for name in ("launch", "replay", *SERVICES):
        sub.add_parser(name, help=f"distributed system: {name} (see `toatrack {name} -h`)",
                       add_help=False)
    return p


# --------------------------------------------------------------------------- helpers


def _load(args: argparse.Namespace) -> Scenario:
    from .scenario import load_scenario

    overrides = list(args.set)
    if args.epochs is not None:
        overrides.append(f"epochs={args.epochs}")
    return load_scenario(args.scenario, overrides=overrides)


def _estimator_list(text: str | None) -> list[str]:
    from .estimators import default_study
    from .estimators import names as known

    if text is None:
        return default_study()
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in known()]
    if bad or not names:
        raise SystemExit(f"toatrack: unknown estimator(s) {', '.join(bad) or '(none)'}; "
                         f"choose from {', '.join(known())}")
    return names


def _progress(total: int, desc: str) -> Any:  # a tqdm bar (untyped)
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", file=sys.stderr, dynamic_ncols=True)


def _pcrb(sc: Scenario, traces: list[RunTrace] | None = None
          ) -> tuple[np.ndarray | None, float | None]:
    """(per-epoch bound, scalar) or (None, None) where the bound does not exist."""
    from .pcrb import rmse_summary
    from .simulator import pcrb_curve

    curve = pcrb_curve(sc, traces)
    if curve is None:
        return None, None
    return curve, rmse_summary(curve)


def _add_pcrb(sc: Scenario, traces: dict[str, list[RunTrace]], summaries: dict[str, dict],
              runs: int, seed: int) -> tuple[np.ndarray | None, float | None]:
    """Each block gets the bound for the measurements its estimator uses."""
    from .simulator import uses_phi

    curve, pcrb_m = _pcrb(sc)
    for name, block in summaries.items():
        if uses_phi(name) and sc.mobiles and pcrb_m is not None:
            c, m = _pcrb(sc, traces[name])
            block.update({"pcrb_rmse_m": m, "pcrb_measurements": "anchors+phi",
                          "pcrb_by_epoch_m": None if c is None else c.tolist()})
        else:
            block.update({"pcrb_rmse_m": pcrb_m, "pcrb_measurements": "anchors"})
        block.update({"runs": runs, "seed": seed})
    return curve, pcrb_m


def _fmt(x: object, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}f}"
    return str(x)


def print_table(summaries: dict, pcrb_m: float | None, runs: int, seed: int) -> None:
    keep = any("range_rms_error_m" in b for b in summaries.values())
    head = ("estimator", "target RMSE m", "mobile RMSE m",
            *(("range err m",) if keep else ("capture ep", "capture %")),
            "final range m", "solve p50 ms", "solve p95 ms")
    rows = []
    for name, b in summaries.items():
        rate = b.get("capture_rate")
        mode_cells = ((_fmt(b.get("range_rms_error_m")),) if keep else
                      (_fmt(b["capture_epoch"]), "-" if rate is None else f"{100 * rate:.0f}"))
        rows.append((name, _fmt(b["target_rmse_m"]), _fmt(b["mobile_rmse_m"]), *mode_cells,
                     _fmt(b["final_range_m"], 2), _fmt(b["solve_ms_p50"], 2),
                     _fmt(b["solve_ms_p95"], 2)))
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    line = "  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))
    print(line)
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))
    print(f"PCRB (target, exact likelihood, anchors only): {_fmt(pcrb_m)} m"
          + "".join(f"; with phi ({n}): {_fmt(b['pcrb_rmse_m'])} m" for n, b in summaries.items()
                    if b.get("pcrb_measurements") == "anchors+phi")
          + f"   runs: {runs}, seeds {seed}..{seed + runs - 1}")


def json_safe(obj: Any) -> Any:
    """NaN and infinities become null: the JSON we write is valid JSON."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def _write_outputs(args: argparse.Namespace, data: dict,
                   draw: Callable[[Path], None]) -> None:
    """--json DATA and --plot (draw(path) renders the figure), creating folders."""
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(json_safe(data), indent=2, allow_nan=False))
        print(f"metrics: {args.json}")
    if args.plot:
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        draw(args.plot)
        print(f"plot: {args.plot}")


# --------------------------------------------------------------------------- commands


def cmd_runs(args: argparse.Namespace) -> int:
    from .catalog import cmd_runs as run

    return run(args)


def cmd_show(args: argparse.Namespace) -> int:
    from .catalog import cmd_show as run

    return run(args)


def cmd_scenarios(args: argparse.Namespace) -> int:
    from .scenario import bundled_scenarios, load_scenario

    for name in bundled_scenarios():
        print(f"{name:15s} {load_scenario(name).description}")
    return 0


def cmd_estimators(args: argparse.Namespace) -> int:
    """Registry listing: name, settings table, phi, default study, summary."""
    from .estimators import default_name, infos

    rows = [(i.name + (" *" if i.name == default_name() else ""),
             f"[estimator.{i.table}]" if i.table else "-", "phi" if i.uses_phi else "",
             "study" if i.default_study else "", i.summary) for i in infos()]
    widths = [max(len(r[c]) for r in rows) for c in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r[:4], widths, strict=True)) + "  " + r[4])
    print("* the default of `toatrack launch`; \"study\": in simulate's default --estimators")
    return 0


def run_study(sc: Scenario, estimators: list[str], runs: int, seed: int, workers: int | None,
              desc: str) -> tuple[Scenario, dict[str, list[RunTrace]], dict[str, dict]]:
    from .simulator import monte_carlo, resolve_study, summarize

    sc = resolve_study(sc, estimators)
    with _progress(runs * len(estimators), desc) as bar:
        traces = monte_carlo(sc, estimators, runs, seed, workers=workers, progress=bar.update)
    nav = sc.navigation
    keep = nav.distance if nav.mode == "keep-distance" else None
    summaries = {n: summarize(traces[n], nav.capture_radius, keep) for n in estimators}
    return sc, traces, summaries


def cmd_simulate(args: argparse.Namespace) -> int:
    if (args.view or args.connect) and not args.rrd:
        print("toatrack simulate: --view and --connect stream the recording: they need "
              "--rrd OUT", file=sys.stderr)
        return 2
    sc = _load(args)
    if sc.file.targets:  # [[targets]]: the multi-target study (issue 18, toatrack.multi)
        from .multi.report import cmd_simulate as simulate_multi

        return simulate_multi(args, sc)
    estimators = _estimator_list(args.estimators)
    seed = sc.seed if args.seed is None else args.seed
    t0 = time.perf_counter()
    sc, traces, summaries = run_study(sc, estimators, args.runs, seed, args.workers,
                                      f"simulate {sc.name}")
    curve, pcrb_m = _add_pcrb(sc, traces, summaries, args.runs, seed)
    print_table(summaries, pcrb_m, args.runs, seed)
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    result = {
        "scenario": sc.name, "source": sc.source, "overrides": args.set, "epochs": sc.epochs,
        "runs": args.runs, "seed": seed, "pcrb_rmse_m": pcrb_m,
        "pcrb_by_epoch_m": None if curve is None else curve.tolist(),
        "kalman_process_noise": sc.estimator.kalman.process_noise,
        "estimators": summaries,
    }
    def draw(path: Path) -> None:
        from .plots import simulate_figure

        simulate_figure(path, sc, traces, summaries, curve, args.runs)

    _write_outputs(args, result, draw)
    if args.rrd:
        record_run(sc, args.rrd_estimator or estimators[0], seed, args.rrd, view=args.view,
                   viewer_port=args.viewer_port, connect=args.connect)
    return 0


def record_run(sc: Scenario, name: str, seed: int, path: Path, view: bool = False,
               viewer_port: int = 9876, connect: str | None = None) -> None:
    """`simulate --rrd`: run `seed` of estimator `name` again, recorded, written as a whole
    at the end (send_columns), and streamed to a viewer with view/connect."""
    import re

    from .recording import RunRecording, install_close_on_signal
    from .simulator import simulate_run

    path.parent.mkdir(parents=True, exist_ok=True)
    run_id = re.sub(r"[^A-Za-z0-9-]+", "-", f"{sc.name}-{name}-seed{seed}")[:64]
    info = {"run": run_id, "scenario": sc.name, "epochs": sc.epochs,
            "dimension": sc.dimension, "mobiles": list(sc.mobile_ids),
            "capture_radius": float(sc.navigation.capture_radius),
            "anchors": {a: [float(v) for v in p] for a, p in sc.anchor_positions().items()}}
    with RunRecording(run_id, path, dimension=sc.dimension,
                      capture_radius=sc.navigation.capture_radius,
                      mobiles=len(sc.mobiles), offline=True, view=view,
                      viewer_port=viewer_port, connect=connect, info=info,
                      segment={"index": 0, "path": str(path), "start_epoch": 0,
                               "target_epoch": sc.epochs - 1, "target_done": True,
                               "stop": {"reason": "end-of-run"}}) as rec:
        restore = install_close_on_signal(rec)  # SIGTERM / Ctrl-C: what was run is written
        try:
            simulate_run(sc, name, seed=seed, recording=rec)
        finally:
            restore()
    where = "".join(f"; sent to the viewer at {u}" for u in rec.viewer_urls)
    print(f"recording: {path} ({name}, seed {seed}){where}; open with: rerun {path}")


def cmd_summarize(args: argparse.Namespace) -> int:
    """summary.json from the recording alone: 0 complete, 1 incomplete (the reason is
    printed), 2 no readable recording."""
    from .recording import RecordingDamaged
    from .services.recorder.rebuild import rebuild

    try:
        s = rebuild(args.path, write=args.write, png=args.write and args.png)
    except (FileNotFoundError, ValueError, RecordingDamaged) as exc:
        print(f"toatrack summarize: {exc}", file=sys.stderr)
        return 2
    rec = s["recording"]
    if args.json:
        print(json.dumps(json_safe(s), indent=2))
    else:
        repaired = [Path(r["path"]).name for r in rec["repaired"] if r["repaired"]]
        print(f"run {s.get('run')}  scenario {s.get('scenario')}  segments "
              f"{', '.join(rec['segments'])}" + (f"  (repaired: {', '.join(repaired)})"
                                                  if repaired else ""))
        print(f"  epochs estimated {s['epochs_estimated']}/{s.get('epochs')}  target RMSE "
              f"{_fmt(s['target_rmse_m'])} m  stop {rec['stop']}")
        print("  recording complete" if rec["complete"] else f"  INCOMPLETE: {rec['reason']}")
    if args.write:
        where = Path(args.path) if Path(args.path).is_dir() else Path(args.path).parent
        print(f"summary: {where / 'summary.json'}")
    return 0 if rec["complete"] else 1


def cmd_sweep(args: argparse.Namespace) -> int:
    from .scenario import ScenarioError

    base = _load(args)
    estimators = _estimator_list(args.estimators)
    seed = base.seed if args.seed is None else args.seed
    values = []
    for v in args.values.split(","):
        v = v.strip()
        try:
            values.append(json.loads(v))
        except json.JSONDecodeError:
            values.append(v)
    results: dict[str, list[float | None]] = {n: [] for n in estimators}
    blocks: list[dict] = []
    pcrbs: list[float | None] = []
    for v in values:
        try:
            sc = base.with_overrides([f"{args.param}={v}"])
        except ScenarioError as exc:
            raise ScenarioError(f"--param {args.param}", str(exc)) from exc
        sc, traces, summaries = run_study(sc, estimators, args.runs, seed, args.workers,
                                          f"{args.param}={v}")
        _, pcrb_m = _add_pcrb(sc, traces, summaries, args.runs, seed)
        pcrbs.append(pcrb_m)
        for n in estimators:
            results[n].append(summaries[n]["target_rmse_m"])
            for key in ("target_rmse_by_epoch_m", "mobile_rmse_by_epoch_m", "range_by_epoch_m",
                        "pcrb_by_epoch_m"):
                summaries[n].pop(key, None)
        blocks.append({"value": v, "pcrb_rmse_m": pcrb_m, "estimators": summaries})
    head = [args.param, *estimators, "PCRB"]
    print("  ".join(f"{h:>14s}" for h in head))
    for i, v in enumerate(values):
        cells = [str(v), *(_fmt(results[n][i]) for n in estimators), _fmt(pcrbs[i])]
        print("  ".join(f"{c:>14s}" for c in cells))
    out = {"scenario": base.name, "param": args.param, "values": values, "runs": args.runs,
           "seed": seed, "target_rmse_m": results, "pcrb_rmse_m": pcrbs, "points": blocks}
    def draw(path: Path) -> None:
        from .plots import sweep_figure

        sweep_figure(path, args.param, values, results, pcrbs,
                     f"{base.name}: average target RMSE ({args.runs} runs per point)")

    _write_outputs(args, out, draw)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
