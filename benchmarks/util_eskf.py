"""The UTIL dataset's own ESKF (IMU + UWB TDOA) on the recorded flights, scored by our protocol.

    python benchmarks/util_eskf.py DATA_DIR --eskf ESKF_DIR [--json out.json]
                                   [--split held-out|tune|all] [--flights a,b]
                                   [--tdoa2-flag per-mode|true]

The peer column of issue 16. ESKF_DIR is the dataset's `scripts/estimation/` (its `main.py`,
`eskf_class.py`, `plot_util.py`, with `../utility/praser.py` beside it), exported by the
user from the dataset's repository (utiasDSL/util-uwb-dataset, no licence: nothing of it is
in toatrack), e.g. `git show HEAD:scripts/estimation/main.py > /tmp/util-eskf/scripts/
estimation/main.py` and the same for the other three files. Their code is imported
UNCHANGED from that path: the module `main.py` itself (its `isin`, `downsamp`, the `ESKF`
class it imports from `eskf_class.py`, and praser's `interp_meas`, `extract_tdoa_meas`);
its extra dependencies (pandas, pyquaternion, scikit-learn, matplotlib) belong in a separate
venv, not in toatrack's:

    python3 -m venv /tmp/eskf-venv
    /tmp/eskf-venv/bin/pip install -e . pandas pyquaternion scikit-learn matplotlib
    /tmp/eskf-venv/bin/python benchmarks/util_eskf.py DATA_DIR \
        --eskf /tmp/util-eskf/scripts/estimation

DATA_DIR is checked against `util_flights_manifest.json` as in `util_flights.py`.

Input: each event log decoded by toatrack's reader (`eventlog.read_eventlog`), arranged as
their CSV would be (`log_to_csv.py`: times (t_ms - start_ms) / 1000 s, start = the earliest
first timestamp of all events; estTDOA -> t_tdoa, idA, idB, tdoa_meas; estAcceleration ->
t_acc, acc_x..z in g; estGyroscope -> t_gyro, gyro_x..z in deg/s; estPose -> t_pose,
pose_x..z), then exactly what main.py does with that CSV:

* lines 80-100: IMU on the accelerometer's time base, the gyro interpolated onto it
  (`interp_meas`); min_t = min(first TDOA, first IMU, first pose time); every time base
  reset to min_t;
* lines 103-104: IMU downsampled by 8 (`downsamp`: three halvings);
* lines 106-118: TDOA: main.py's switch `TDOA2` (line 72, published as `True`), which its
  user sets for the data at hand, is set per flight from the flight's mode (default
  `--tdoa2-flag per-mode`): a TDOA2 flight keeps the eight consecutive pairs (7,0), (0,1),
  ... (6,7) (`extract_tdoa_meas`), each downsampled by 8; a TDOA3 flight takes the `else`
  branch (line 118: all pairs, downsampled by 8). `--tdoa2-flag true` keeps the published
  `True` for every flight: a TDOA3 flight then keeps only its consecutive pairs (about a
  sixth of them) and the filter starves (measured: 14 of the 19 TDOA3 flights diverge
  against 9 of 19 per mode). Per mode reproduces issue 16's quoted figures (30 of 40
  converged, 10 diverged);
* lines 120-122: pairs sorted by time;
* lines 126-142: the merged time base t = unique(IMU and UWB times), X0 = (1.25, 0, 0.07)
  position and zero velocity, q0 = identity, P0 = diag(0.1^2) for position, velocity and
  attitude: the filter starts at the log's start (on the floor), not at takeoff;
* lines 146-157: the loop: for k = 1..K-1, the IMU and UWB samples at t[k-1] (`isin`),
  `eskf.predict(imu, t[k] - t[k-1], imu_check, k)`, then `eskf.UWB_correct(...)` if a
  pair is at t[k-1]. The ESKF's tuning (its module constants, std_uwb_tdoa, the 5-sigma
  gate, the lever arm t_uv) is untouched.

Scoring (toatrack.flight_score.score, as for our trackers): one output row per k at t[k]
(back on the flight's time base); the position scored is the TAG's, Xpo + C(q) t_uv with
the ESKF's own attitude q_list and lever arm, because our truth is the tag's (main.py
compares the body position Xpo with the Vicon body position; the difference is the 9 cm
lever arm). Velocity Xpo[:, 3:6]; covariance: the ESKF's posterior error-state position
block Ppo[:, :3, :3] (of the body position; the lever arm's attitude term, ~1 cm, is
left out), so NEES is its own. Window: takeoff + 3 s to landing; divergence: RMSE > 1 m,
also when the estimate turns non-finite. "used"/"rejected": pairs that passed / failed
their 5-sigma gate (seen as Ppo[k] == Ppr[k] after UWB_correct). CPU time per flight is
the loop's process time (their code is pure-Python numpy and pyquaternion: about 2 ms
per step on a shared 2-core machine, 2-3x faster than real time; not a fair cost
comparison with our trackers, only a note).

Deviations from main.py: the input comes from our reader instead of pandas reading the
CSV (same numbers: the CSV holds the same float64 values as text); main.py's error
computation (a smoothing spline of the Vicon position over the whole log, lines 163-184)
and plots are replaced by our protocol; nothing else.

Measured (2026-12-22, per mode, 40 flights, 630 s on a loaded 2-core machine): 30 of 40
converged, median 0.316 m over those (0.26-0.50), 10 diverged (1.9-510 m), as issue 16
quotes; held-out flights 17: median 0.29 m, p95 0.59 m, z 0.24 m, divergences 3; NEES in
its band on none (the filter is over-confident: NEES 6-35 where the band is about 2.4-3.7).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from util_flights import MANIFEST, _f, aggregate, groups, verify  # noqa: E402


def load_their_main(eskf_dir: Path) -> ModuleType:
    """Their main.py as a module (its __main__ block does not run); it imports their ESKF
    class and praser from eskf_dir and eskf_dir/../utility."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    main_py = eskf_dir / "main.py"
    for need in (main_py, eskf_dir / "eskf_class.py", eskf_dir / "plot_util.py",
                 eskf_dir.parent / "utility" / "praser.py"):
        if not need.is_file():
            raise FileNotFoundError(f"{need} is missing (export the dataset's scripts/estimation "
                                    "and scripts/utility/praser.py)")
    sys.path.insert(0, str(eskf_dir))
    spec = importlib.util.spec_from_file_location("util_eskf_their_main", main_py)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def csv_columns(log) -> tuple[dict[str, np.ndarray], float]:
    """The columns main.py reads, as log_to_csv.py would write them, and the offset (s) that
    brings their times back to the flight's (timestamp_us / 1e6)."""
    start_ms = min(float(ev["timestamp"][0]) / 1000.0 for ev in log.events.values()
                   if len(ev["timestamp"]))

    def stamp(ev):
        return (np.asarray(ev["timestamp"], float) / 1000.0 - start_ms) / 1000

    td, acc = log.event("estTDOA"), log.event("estAcceleration")
    gyr, pose = log.event("estGyroscope"), log.event("estPose")
    tdoa = np.stack([stamp(td), np.asarray(td["idA"], float), np.asarray(td["idB"], float),
                     np.asarray(td["distanceDiff"], float)], 1)
    a = np.stack([stamp(acc)] + [np.asarray(acc[f"acc.{c}"], float) for c in "xyz"], 1)
    g = np.stack([stamp(gyr)] + [np.asarray(gyr[f"gyro.{c}"], float) for c in "xyz"], 1)
    p = np.stack([stamp(pose)] + [np.asarray(pose[f"locSrv.{c}"], float) for c in "xyz"], 1)
    return {"tdoa": tdoa, "acc": a, "gyr": g, "pose": p}, start_ms / 1000.0


def run_their_eskf(m: ModuleType, cols: dict, anchor_position: np.ndarray,
                   tdoa2_branch: bool = True) -> dict:
    """main.py lines 80-157 on the columns (see the module docstring); returns the time
    base t (their, from min_t), Xpo, q_list, Ppo, gate counts, CPU s and min_t."""
    tdoa, acc, gyr, gt_pose = (cols["tdoa"].copy(), cols["acc"], cols["gyr"], cols["pose"])
    t_vicon = gt_pose[:, 0]
    t_imu = acc[:, 0]
    gyr_x_syn = m.interp_meas(gyr[:, 0], gyr[:, 1], t_imu).reshape(-1, 1)
    gyr_y_syn = m.interp_meas(gyr[:, 0], gyr[:, 2], t_imu).reshape(-1, 1)
    gyr_z_syn = m.interp_meas(gyr[:, 0], gyr[:, 3], t_imu).reshape(-1, 1)
    imu = np.concatenate((acc[:, 1:], gyr_x_syn, gyr_y_syn, gyr_z_syn), axis=1)
    min_t = min(tdoa[0, 0], t_imu[0], t_vicon[0])
    t_imu = (t_imu - min_t).reshape(-1, 1)
    tdoa[:, 0] = tdoa[:, 0] - min_t
    t_imu = m.downsamp(t_imu)
    imu = m.downsamp(imu)
    if tdoa2_branch:
        parts = m.extract_tdoa_meas(tdoa[:, 0], tdoa[:, 1:4])
        tdoa_c = np.concatenate([m.downsamp(x) for x in parts], axis=0)
    else:
        tdoa_c = m.downsamp(tdoa)
    sort_id = np.argsort(tdoa_c[:, 0])
    t_uwb = tdoa_c[sort_id, 0].reshape(-1, 1)
    uwb = tdoa_c[sort_id, 1:4]
    t = np.unique(np.sort(np.concatenate((t_imu, t_uwb))))
    K = t.shape[0]
    X0 = np.zeros((6, 1))
    X0[0] = 1.25
    X0[1] = 0.0
    X0[2] = 0.07
    q0 = m.Quaternion([1, 0, 0, 0])
    std_xy0 = 0.1
    std_z0 = 0.1
    std_vel0 = 0.1
    std_rp0 = 0.1
    std_yaw0 = 0.1
    P0 = np.diag([std_xy0**2, std_xy0**2, std_z0**2, std_vel0**2, std_vel0**2, std_vel0**2,
                  std_rp0**2, std_rp0**2, std_yaw0**2])
    eskf = m.ESKF(X0, q0, P0, K)
    used = gated = 0
    error = None
    c0 = time.process_time()
    k_done = K
    with np.errstate(all="ignore"):
        for k in range(1, K):
            try:
                imu_k, imu_check = m.isin(t_imu, t[k - 1])
                uwb_k, uwb_check = m.isin(t_uwb, t[k - 1])
                dt = t[k] - t[k - 1]
                eskf.predict(imu[imu_k, :], dt, imu_check, k)
                if uwb_check:
                    eskf.UWB_correct(uwb[uwb_k, :], anchor_position, k)
                    if np.array_equal(eskf.Ppo[k], eskf.Ppr[k]):
                        gated += 1
                    else:
                        used += 1
            except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
                error = f"step {k}: {type(exc).__name__}: {exc}"
                k_done = k
                break
    cpu = time.process_time() - c0
    Xpo, q, Ppo = eskf.Xpo.copy(), eskf.q_list.copy(), eskf.Ppo.copy()
    if k_done < K:  # their filter raised: the rest of the track is undefined
        Xpo[k_done:] = np.nan
        q[k_done:] = np.nan
        Ppo[k_done:] = np.nan
    return {"t": t, "Xpo": Xpo, "q": q, "Ppo": Ppo, "t_uv": np.squeeze(eskf.t_uv),
            "min_t": float(min_t), "used": used, "gated": gated, "cpu_s": cpu,
            "steps": K, "imu": len(t_imu), "uwb": len(t_uwb), "error": error}


def tag_position(Xpo: np.ndarray, q_wxyz: np.ndarray, t_uv: np.ndarray) -> np.ndarray:
    """Xpo + C(q) t_uv (their measurement model's tag position), q in (w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    pos = np.full((len(Xpo), 3), np.nan)
    ok = np.isfinite(q_wxyz).all(1) & (np.linalg.norm(q_wxyz, axis=1) > 0) \
        & np.isfinite(Xpo[:, :3]).all(1)
    if ok.any():
        xyzw = q_wxyz[ok][:, [1, 2, 3, 0]]
        pos[ok] = Xpo[ok, :3] + Rotation.from_quat(xyzw).apply(t_uv)
    return pos


def run_flight(m: ModuleType, data_dir: Path, entry: dict, survey: str,
               tdoa2_flag: str = "per-mode") -> dict:
    from toatrack.estimators.tdoa_pairs import Output
    from toatrack.eventlog import read_eventlog
    from toatrack.flight_score import score
    from toatrack.flights import load_flight

    path = data_dir / entry["path"]
    flight = load_flight(path, data_dir / survey, name=entry["name"], mode=entry["mode"])
    cols, offset = csv_columns(read_eventlog(path))
    branch = tdoa2_flag == "true" or entry["mode"] == "TDOA2"
    w0 = time.perf_counter()
    r = run_their_eskf(m, cols, flight.anchors, tdoa2_branch=branch)
    wall = time.perf_counter() - w0
    t = r["t"] + r["min_t"] + offset
    pos = tag_position(r["Xpo"], r["q"], r["t_uv"])
    cov = r["Ppo"][:, :3, :3]
    out = Output(t=t, position=pos, velocity=r["Xpo"][:, 3:6], covariance=cov,
                 start=float(t[0]), acquired_at=float(t[0]), rejected={"gate": r["gated"]},
                 used=r["used"], pairs=r["uwb"], cpu_s=r["cpu_s"], wall_s=wall)
    assert flight.truth is not None
    to, la = flight.truth.takeoff(), flight.truth.landing()
    assert to is not None and la is not None
    with np.errstate(all="ignore"):
        s = score(flight, out, to, la)
    w = (t >= to + 3.0) & (t <= la)
    finite = bool(np.isfinite(pos[w]).all())
    if not finite or s.get("rmse") is None or not math.isfinite(s["rmse"]):
        s["diverged"] = True
    s.update(tracker="eskf", date=entry["date"], obstacle=entry["obstacle"],
             split=entry["split"], tdoa_branch="TDOA2" if branch else "else",
             finite=finite, eskf_error=r["error"], steps=r["steps"], imu_used=r["imu"],
             uwb_offered=r["uwb"], wall_s=wall,
             cpu_us_per_step=1e6 * r["cpu_s"] / max(r["steps"], 1))
    return s


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_dir", type=Path)
    ap.add_argument("--eskf", type=Path, required=True,
                    help="the dataset's scripts/estimation directory (their code, unchanged)")
    ap.add_argument("--split", choices=("all", "tune", "held-out"), default="all")
    ap.add_argument("--flights", default=None, help="comma-separated flight names")
    ap.add_argument("--tdoa2-flag", choices=("per-mode", "true"), default="per-mode",
                    help="main.py's TDOA2 switch: set from each flight's mode (default) or "
                         "True for every flight as published (TDOA3 flights: consecutive "
                         "pairs only)")
    ap.add_argument("--json", type=Path, default=None, help="write every figure here")
    args = ap.parse_args(argv)
    manifest = json.loads(MANIFEST.read_text())
    problems = verify(args.data_dir, manifest)
    if problems:
        print(f"util_eskf: {args.data_dir} does not match the manifest: {problems[0]}"
              + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""),
              file=sys.stderr)
        return 2
    try:
        m = load_their_main(args.eskf.resolve())
    except (FileNotFoundError, ImportError) as exc:
        print(f"util_eskf: cannot load the dataset's ESKF from {args.eskf}: {exc}",
              file=sys.stderr)
        return 2
    flights = [e for e in manifest["flights"]
               if (args.split == "all" or e["split"] == args.split)
               and (args.flights is None or e["name"] in args.flights.split(","))]
    # held-out flights first (if time runs out, those are the ones that count)
    flights.sort(key=lambda e: e["split"] != "held-out")
    t0 = time.perf_counter()
    rows = []
    print("flight  split  mode  obstacle  RMSE  p95  z  NEES  used/offered  wall_s  note")
    for e in flights:
        s = run_flight(m, args.data_dir, e, manifest["surveys"][e["date"]]["path"], args.tdoa2_flag)
        rows.append(s)
        note = "DIVERGED" if s["diverged"] else ""
        if s["eskf_error"]:
            note += f" ({s['eskf_error']})"
        print(f"{s['flight']}  {s['split']}  {s['mode']}  {s['obstacle']}  {_f(s['rmse'])}  "
              f"{_f(s.get('p95'))}  {_f(s.get('rmse_z'))}  "
              f"{_f(s.get('nees'), 2)}{'' if s.get('nees_in_band') else '*'}  "
              f"{s.get('used')}/{s['uwb_offered']}  {s['wall_s']:.1f}  {note}", flush=True)
    print("(* NEES outside its 95 % band)")
    for g, a in groups(rows).items():
        conv = [r for r in rows if f"{g.split('=')[0]}={r[g.split('=')[0]]}" == g
                and not r["diverged"]]
        print(f"eskf {g:30s} n={a['flights']:2d} median {_f(a['median_rmse_m'])} m, "
              f"p95 {_f(a['median_p95_m'])} m, z {_f(a['median_z_rmse_m'])} m, "
              f"diverged {a['divergences']}, converged median "
              f"{_f(aggregate(conv).get('median_rmse_m'))} m, NEES in band "
              f"{a['nees_in_band']}, {_f(a['median_realtime_factor'], 0)}x real time")
    wall = time.perf_counter() - t0
    if args.json:
        from toatrack.flight_recording import _json_safe

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(_json_safe(
            {"protocol": "issue 16", "peer": "UTIL dataset ESKF (scripts/estimation, "
             "unchanged)", "tdoa2_flag": args.tdoa2_flag, "wall_s": wall,
             "all": aggregate(rows), "groups": groups(rows), "flights": rows}), indent=1))
    for split in ("held-out", "tune"):
        sel = [r for r in rows if r["split"] == split]
        a = aggregate(sel)
        if a["flights"]:
            print(f"{split} flights {a['flights']}: median {_f(a['median_rmse_m'], 2)} m, p95 "
                  f"{_f(a['median_p95_m'], 2)} m, z {_f(a['median_z_rmse_m'], 2)} m, "
                  f"divergences {a['divergences']}")
    print(f"eskf: {sum(not r['diverged'] for r in rows)} of {len(rows)} converged, "
          f"wall {wall:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
