"""The recorded UTIL flights through the pair trackers, scored by the protocol of issue 16.

    python benchmarks/util_flights.py DATA_DIR [--json out.json] [--plot fig.png]
                                               [--split held-out|tune|all] [--workers N]
    python benchmarks/util_flights.py DATA_DIR --calibrate  # per-anchor error stds (0425)

DATA_DIR holds the dataset's commit 71d6566 as extracted by
`../shared/tools/util_extract.sh GIT_DIR DATA_DIR` (or by hand: `git ls-tree -r -l 71d6566
-- 2_data/sd-card-data 3_scripts/survey`, then `git cat-file blob SHA > path` for each
present blob). Every file is checked against its git blob SHA-1 in
`util_flights_manifest.json` first (a missing or different file: one line, exit 2).

Protocol: each flight starts at takeoff (truth above 0.3 m) from a prior-free fix of the
first 0.5 s of pairs, and is scored from takeoff + 3 s to landing (flight_score.py): 3-D
RMSE, p95, x/y/z RMSE, NEES in its 95 % band, divergence (RMSE > 1 m), acquisition time,
CPU time per pair. Trackers: `map` with the settings of `util_flights_settings.json`
(tuned on the 0425 flights only) and the TDOA-only CV EKF `ekf` (its settings tuned the
same way). 0426 and 0607 are held out. The last line:
`held-out flights N: median R m, p95 P m, z Z m, divergences D` (map's).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
MANIFEST = HERE / "util_flights_manifest.json"
SETTINGS = HERE / "util_flights_settings.json"
# the dataset's own ESKF (IMU + UWB, scripts/estimation/ of the dataset) as issue 16 reports
# it, run as published on these 40 logs (not re-run here: see docs/real-flights.md)
ESKF_QUOTED = {"flights": 40, "converged": 30, "median_rmse_m": 0.31,
               "converged_range_m": [0.26, 0.50], "diverged": 10,
               "diverged_range_m": [1.8, 508.0]}


def git_blob_sha1(path: Path) -> str:
    """What `git hash-object` prints: sha1 of "blob <size>\\0" + content."""
    data = path.read_bytes()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def verify(data_dir: Path, manifest: dict) -> list[str]:
    """Problems of DATA_DIR against the manifest (empty: every file present and equal)."""
    out = []
    for entry in [*manifest["surveys"].values(), *manifest["flights"]]:
        p = data_dir / entry["path"]
        if not p.is_file():
            out.append(f"missing {entry['path']}")
        elif git_blob_sha1(p) != entry["sha1"]:
            out.append(f"{entry['path']}: SHA-1 differs from the manifest's {entry['sha1']}")
    return out


def run_one(job: tuple) -> dict:
    """Score one flight with one tracker (a worker's task)."""
    data_dir, entry, survey, tracker, settings = job
    from toatrack.flight_cli import track_flight
    from toatrack.flights import load_flight

    f = load_flight(Path(data_dir) / entry["path"], Path(data_dir) / survey,
                    name=entry["name"], mode=entry["mode"])
    _, s = track_flight(f, tracker, settings)
    s.update(date=entry["date"], obstacle=entry["obstacle"], split=entry["split"])
    return s


def _med(v: list) -> float | None:
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.median(v)) if v else None


def aggregate(rows: list[dict]) -> dict:
    if not rows:
        return {"flights": 0}
    return {"flights": len(rows),
            "median_rmse_m": _med([r["rmse"] for r in rows]),
            "median_p95_m": _med([r["p95"] for r in rows]),
            "median_z_rmse_m": _med([r["rmse_z"] for r in rows]),
            "max_rmse_m": max(r["rmse"] for r in rows),
            "divergences": sum(bool(r["diverged"]) for r in rows),
            "acquired_within_2s": sum(bool(r["acquired"]) for r in rows),
            "nees_in_band": sum(bool(r["nees_in_band"]) for r in rows),
            "median_cpu_us_per_pair": _med([r["cpu_us_per_pair"] for r in rows]),
            "median_realtime_factor": _med([r["realtime_factor"] for r in rows])}


def groups(rows: list[dict]) -> dict:
    out = {}
    for key in ("split", "mode", "obstacle"):
        for v in sorted({r[key] for r in rows}):
            out[f"{key}={v}"] = aggregate([r for r in rows if r[key] == v])
    return out


def _f(x, d=3) -> str:
    return "-" if x is None else f"{x:.{d}f}" if isinstance(x, float) else str(x)


def print_table(results: dict) -> None:
    names = list(results)
    head = ["flight", "split", "mode", "obstacle"]
    for n in names:
        head += [f"{n} RMSE", f"{n} p95", f"{n} z", f"{n} NEES"]
    print("  ".join(head))
    base = results[names[0]]
    for i, r in enumerate(base):
        cells = [r["flight"], r["split"], r["mode"], r["obstacle"]]
        for n in names:
            s = results[n][i]
            cells += [_f(s["rmse"]), _f(s["p95"]), _f(s["rmse_z"]),
                      _f(s["nees"], 2) + ("" if s["nees_in_band"] else "*")]
        print("  ".join(cells))
    print("(* NEES outside its 95 % band)")
    for n in names:
        for g, a in groups(results[n]).items():
            print(f"{n:4s} {g:38s} n={a['flights']:2d} median {_f(a['median_rmse_m'])} m, "
                  f"p95 {_f(a['median_p95_m'])} m, z {_f(a['median_z_rmse_m'])} m, "
                  f"max {_f(a['max_rmse_m'])} m, diverged {a['divergences']}, acquired<=2s "
                  f"{a['acquired_within_2s']}, NEES in band {a['nees_in_band']}, "
                  f"{_f(a['median_cpu_us_per_pair'], 0)} us/pair, "
                  f"{_f(a['median_realtime_factor'], 0)}x real time")


def plot(path: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = next(iter(results.values()))
    x = np.arange(len(base))
    fig, ax = plt.subplots(figsize=(13, 4.5))
    width = 0.8 / len(results)
    colors = {"map": "tab:cyan", "ekf": "tab:gray"}
    for k, (n, rows) in enumerate(results.items()):
        ax.bar(x + (k - (len(results) - 1) / 2) * width, [min(r["rmse"], 1.2) for r in rows],
               width, label=f"{n} (TDOA only)", color=colors.get(n))
    ax.axhline(ESKF_QUOTED["median_rmse_m"], color="tab:red", ls="--", lw=1,
               label="dataset's ESKF (IMU + UWB): median 0.31 m, 10 of 40 diverged "
                     "(issue 16)")
    ax.axhline(0.25, color="k", ls=":", lw=1, label="goal: held-out median 0.25 m")
    held = [i for i, r in enumerate(base) if r["split"] != "tune"]
    if held:
        ax.axvspan(held[0] - 0.5, held[-1] + 0.5, color="tab:green", alpha=0.06,
                   label="held out (0426, 0607)")
    ax.set_xticks(x, [r["flight"].replace("-traj", "/") + ("*" if r["mode"] == "TDOA3" else "")
                      for r in base], rotation=90, fontsize=7)
    ax.set_ylabel("airborne 3-D RMSE (m)")
    ax.set_title("UTIL flights: per-flight RMSE, takeoff + 3 s to landing (* TDOA3)")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def calibrate(data_dir: Path, manifest: dict, window: float = 0.25) -> dict:
    """Each anchor's range-error std on the tuning flights (0425): the pair residuals
    against the truth, split into per-anchor errors over windows of `window` s (least
    squares, zero-sum), robust std per anchor."""
    from toatrack.flights import load_flight

    est = []
    for e in manifest["flights"]:
        if e["split"] != "tune":
            continue
        f = load_flight(data_dir / e["path"], data_dir / manifest["surveys"][e["date"]]["path"])
        assert f.truth is not None
        to, la = f.truth.takeoff(), f.truth.landing()
        assert to is not None and la is not None
        p = f.pairs.window(to + 3.0, la)
        x = f.truth.at(p.t)
        an = f.anchors
        r = p.d - (np.linalg.norm(an[p.b] - x, axis=1) - np.linalg.norm(an[p.a] - x, axis=1))
        n = len(an)
        k = np.floor((p.t - p.t[0]) / window).astype(int)
        for w in np.unique(k):
            s = (k == w) & (np.abs(r) < 2.0)
            if s.sum() < n + 4:
                continue
            A = np.zeros((int(s.sum()) + 1, n))
            rows = np.arange(int(s.sum()))
            A[rows, p.b[s]] = 1.0
            A[rows, p.a[s]] -= 1.0
            A[-1] = 1.0
            sol, _, rank, _ = np.linalg.lstsq(A, np.append(r[s], 0.0), rcond=None)
            if rank == n:
                est.append(sol)
    E = np.asarray(est)
    med = np.median(E, 0)
    std = 1.4826 * np.median(np.abs(E - med), 0)
    return {"anchor_error_std": [round(float(v), 4) for v in std],
            "_anchor_offsets_median": [round(float(v), 4) for v in med],
            "_windows": len(E)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--split", choices=("all", "tune", "held-out"), default="all")
    ap.add_argument("--trackers", default="map,ekf")
    ap.add_argument("--flights", default=None, help="comma-separated flight names")
    ap.add_argument("--settings", type=Path, default=SETTINGS,
                    help="tracker settings per tracker (default: the tuned file)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="write every figure here")
    ap.add_argument("--plot", type=Path, default=None, help="per-flight RMSE figure")
    ap.add_argument("--calibrate", action="store_true",
                    help="print the per-anchor error stds of the 0425 flights and exit")
    args = ap.parse_args(argv)
    manifest = json.loads(MANIFEST.read_text())
    problems = verify(args.data_dir, manifest)
    if problems:
        print(f"util_flights: {args.data_dir} does not match the manifest: {problems[0]}"
              + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""),
              file=sys.stderr)
        return 2
    if args.calibrate:
        print(json.dumps(calibrate(args.data_dir, manifest), indent=1))
        return 0
    settings = json.loads(args.settings.read_text()) if args.settings.exists() else {}
    flights = [e for e in manifest["flights"]
               if (args.split == "all" or e["split"] == args.split)
               and (args.flights is None or e["name"] in args.flights.split(","))]
    trackers = args.trackers.split(",")
    jobs = [(str(args.data_dir), e, manifest["surveys"][e["date"]]["path"], t,
             {k: v for k, v in settings.get(t, {}).items() if not k.startswith("_")})
            for t in trackers for e in flights]
    t0 = time.perf_counter()
    out: list[dict] = []
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            for i, r in enumerate(pool.map(run_one, jobs), 1):
                out.append(r)
                print(f"[{i}/{len(jobs)}] {r['tracker']} {r['flight']} {_f(r['rmse'])} m",
                      file=sys.stderr, flush=True)
    else:
        for i, job in enumerate(jobs, 1):
            out.append(run_one(job))
            r = out[-1]
            print(f"[{i}/{len(jobs)}] {r['tracker']} {r['flight']} {_f(r['rmse'])} m",
                  file=sys.stderr, flush=True)
    results = {t: [r for r in out if r["tracker"] == t] for t in trackers}
    print_table(results)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        from toatrack.flight_recording import _json_safe

        args.json.write_text(json.dumps(_json_safe(
            {"protocol": "issue 16", "settings": settings, "eskf_quoted": ESKF_QUOTED,
             "wall_s": time.perf_counter() - t0, "groups": {t: groups(r)
                                                            for t, r in results.items()},
             "flights": results}), indent=1))
    if args.plot:
        plot(args.plot, results)
    held = [r for r in results[trackers[0]] if r["split"] == "held-out"]
    a = aggregate(held)
    if a["flights"]:
        print(f"held-out flights {a['flights']}: median {_f(a['median_rmse_m'], 2)} m, p95 "
              f"{_f(a['median_p95_m'], 2)} m, z {_f(a['median_z_rmse_m'], 2)} m, "
              f"divergences {a['divergences']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
