"""Generalization: map, kalman and pf (and the PCRB) on generated scenes nobody tuned for.

    python benchmarks/generalize.py --scenes 34 --runs 3 --workers 1      # 204 eval scenes
    python benchmarks/generalize.py --seeds tuning --family hall3d --quick  # fast iteration
    python benchmarks/generalize.py --bundled --runs 5                      # bundled scenes
    python benchmarks/generalize.py --scenes 4 --pf-particles 10000 --pf-check 6

Scenes come from `toatrack.scenes.generate(family, seed)`: `--scenes N` per family, the
first N seeds of EVAL_SEEDS (or TUNING_SEEDS with `--seeds tuning`: tune there, report on
eval), families interleaved so a run cut short (`--max-minutes`) stays balanced. Per scene
(one task of `--workers`): the estimators' scenario hooks once (the Kalman tuning shared by
kalman, map and pf), the anchors-only PCRB once, `--runs` paired closed-loop runs per
estimator (seeds: the scene's seed + r), the PCRB with each estimator's own measurements
(phi along its runs' true mobile paths for map and pf). pf needs the paper noise model: on
UWB scenes only map and kalman run.

Per family and estimator it prints (and writes, `--json`, with every scene, estimator and
run): RMSE (median scene), dB to its PCRB, dB to kalman and to pf (paired runs; median and
worst scene), NEES mean (median scene, and the share of scenes within [0.7, 1.5] x the
dimension), 2-sigma coverage against the chi-square value, divergences (a run whose RMSE
is > 3x its scene's median run of that estimator or > 5x the scene's anchors-only PCRB),
capture epoch (capture-mode runs), CPU ms per epoch; with `--pf-particles P`, pf runs
again with P particles on runs 0-1 of those of the first `--pf-check` scenes that have the
paper noise (is the reference converged?). The figure (`--figure`, default
docs/results/generalize.png): per family, the distribution over scenes of dB to the PCRB
and of NEES / dimension, per estimator.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from toatrack.estimators import for_scenario, get
from toatrack.scenario import Scenario, bundled_scenarios, load_scenario
from toatrack.scenes import EVAL_SEEDS, FAMILIES, TUNING_SEEDS, generate
from toatrack.scoring import per_run_block, score_trace, two_sigma_expected
from toatrack.simulator import pcrb_curve, resolve_study, simulate_run

ROOT = Path(__file__).resolve().parents[1]
ESTIMATORS = ("map", "kalman", "pf")
DIVERGE_MEDIAN, DIVERGE_PCRB = 3.0, 5.0
NEES_BAND = (0.7, 1.5)


# --------------------------------------------------------------------------- one scene


def _timed_run(sc: Scenario, name: str, seed: int, est) -> tuple[dict, object]:
    """One closed-loop run: its per_run row, worst error and CPU ms per epoch."""
    cpu: list[float] = []
    step = est.step

    def timed(*a, **k):
        c0 = time.thread_time()
        out = step(*a, **k)
        cpu.append(time.thread_time() - c0)
        return out

    est.step = timed
    try:
        tr = simulate_run(sc, name, seed=seed, estimator=est)
    finally:
        del est.step
    s = score_trace(tr)
    row = per_run_block([s], [seed], sc.navigation.capture_radius)[0]
    if not sc.mobiles or sc.navigation.mode != "capture":
        row["capture_epoch"] = None
    err = np.sqrt(s.target_sq)
    finite = err[np.isfinite(err)]  # an estimator with no track yet may report NaN
    row.update({"max_error_m": float(finite.max()) if len(finite) else None,
                "final_error_m": float(err[-1]) if np.isfinite(err[-1]) else None,
                "cpu_ms_p50": 1e3 * float(np.median(cpu)),
                "nonfinite": int(np.sum(~np.isfinite(s.target_sq)))})
    return row, tr


def _rms(curve) -> float | None:
    return None if curve is None else float(np.sqrt(np.mean(np.square(curve))))


def scene_meta(sc: Scenario) -> dict:
    nav = sc.navigation
    return {"name": sc.name, "description": sc.description, "dimension": sc.dimension,
            "noise": sc.noise.model, "anchors": len(sc.anchors), "mobiles": len(sc.mobiles),
            "mode": nav.mode if sc.mobiles else None,
            "law": nav.law if sc.mobiles else None, "epochs": sc.epochs,
            "epoch_interval": sc.epoch_interval, "seed": sc.seed}


def run_scene(task: dict) -> dict:
    """Everything measured on one scene (a worker's task)."""
    t0 = time.time()
    sc = (generate(task["family"], task["seed"]) if task["kind"] == "generated"
          else load_scenario(task["family"]))
    overrides = list(task.get("overrides") or [])
    if task.get("epochs"):
        overrides.append(f"epochs={min(sc.epochs, task['epochs'])}")
    if overrides:
        sc = sc.with_overrides(overrides)
    names = [n for n in task["estimators"] if n != "pf" or _pf_ok(sc)]
    sc = resolve_study(sc, names)
    bound = pcrb_curve(sc)
    out = {"family": task["family"], "scene_seed": task["seed"], **scene_meta(sc),
           "kalman_process_noise": sc.estimator.kalman.process_noise,
           "pcrb_m": _rms(bound), "pcrb_by_estimator": {}, "runs": {}}
    for name in names:
        est = for_scenario(sc, name)
        rows, traces = [], []
        for r in range(task["runs"]):
            try:
                row, tr = _timed_run(sc, name, sc.seed + r, est)
                traces.append(tr)
            except Exception as exc:  # a crash is a result: recorded, counted as diverged
                row = {"seed": sc.seed + r, "target_rmse_m": None,
                       "error": f"{type(exc).__name__}: {exc}"}
            rows.append(row)
        own = bound
        if get(name).uses_phi and sc.mobiles and bound is not None and traces:
            own = pcrb_curve(sc, traces)
        out["pcrb_by_estimator"][name] = _rms(own)
        out["runs"][name] = rows
    if task.get("pf_particles") and "pf" in names:
        ref = sc.with_overrides([f"estimator.pf.particles={task['pf_particles']}"])
        est = for_scenario(ref, "pf")
        out["pf_check"] = {"particles": task["pf_particles"], "runs": [
            _timed_run(ref, "pf", sc.seed + r, est)[0] for r in range(min(2, task["runs"]))]}
    mark_divergences(out)
    out["wall_s"] = time.time() - t0
    return out


def _pf_ok(sc: Scenario) -> bool:
    return sc.noise.model == "paper"


def mark_divergences(scene: dict) -> None:
    """`diverged` on every run: RMSE > 3x the median run of its estimator in this scene, or
    > 5x the scene's anchors-only PCRB."""
    for rows in scene["runs"].values():
        ok = [r["target_rmse_m"] for r in rows if r["target_rmse_m"] is not None]
        med = float(np.median(ok)) if ok else math.inf
        for r in rows:
            e = r["target_rmse_m"]
            r["diverged"] = bool(e is None or not math.isfinite(e) or e > DIVERGE_MEDIAN * med
                                 or (scene["pcrb_m"] is not None
                                     and e > DIVERGE_PCRB * scene["pcrb_m"]))


# --------------------------------------------------------------------------- summaries


def _scene_rmse(rows: list[dict], upto: int | None = None) -> float:
    """RMS of the runs' RMSEs (equal epochs: the scene's RMSE); a crashed run is left out
    here (and counted as diverged)."""
    rs = [r["target_rmse_m"] for r in rows[:upto] if r["target_rmse_m"] is not None]
    return float(np.sqrt(np.mean(np.square(rs)))) if rs else math.nan


def _db(a: float, b: float | None) -> float | None:
    ok = a and b and math.isfinite(a) and math.isfinite(b)
    return 20.0 * math.log10(a / b) if ok else None


def _nanmean(x) -> float | None:
    a = np.array([v for v in x if v is not None], dtype=float)
    return float(a.mean()) if a.size else None


def scene_summary(scene: dict, name: str) -> dict:
    """One estimator on one scene: RMSE over its runs, dB to its PCRB, to kalman and to pf
    (on the runs both have), NEES mean, 2-sigma coverage."""
    rows = scene["runs"][name]
    rmse = _scene_rmse(rows)
    out = {"rmse_m": rmse, "db_to_pcrb": _db(rmse, scene["pcrb_by_estimator"].get(name)),
           "nees_mean": _nanmean(r.get("target_nees_mean") for r in rows),
           "within_2sigma": _nanmean(r.get("target_nees_within_2sigma") for r in rows),
           "diverged": sum(r["diverged"] for r in rows), "runs": len(rows)}
    for ref in ("kalman", "pf"):
        other = scene["runs"].get(ref)
        if other and ref != name:
            n = min(len(rows), len(other))
            out[f"db_to_{ref}"] = _db(_scene_rmse(rows, n), _scene_rmse(other, n))
    return out


def _pct(x, q) -> float | None:
    a = np.array([v for v in x if v is not None and math.isfinite(v)], dtype=float)
    return float(np.percentile(a, q)) if a.size else None


def family_summary(scenes: list[dict], name: str) -> dict | None:
    """Per family and estimator: medians over scenes, the worst scene, the run counts."""
    have = [s for s in scenes if name in s["runs"]]
    if not have:
        return None
    per = [scene_summary(s, name) for s in have]
    rows = [r for s in have for r in s["runs"][name]]
    dims = [s["dimension"] for s in have]
    nees_ratio = [p["nees_mean"] / d for p, d in zip(per, dims, strict=True)
                  if p["nees_mean"] is not None]
    cover = [p["within_2sigma"] for p in per if p["within_2sigma"] is not None]
    expect = [two_sigma_expected(d) for p, d in zip(per, dims, strict=True)
              if p["within_2sigma"] is not None]
    caps = [r.get("capture_epoch") for s in have for r in s["runs"][name]
            if s["mode"] == "capture" and "error" not in r]
    caught = [c for c in caps if c is not None]
    return {
        "scenes": len(have), "runs": len(rows),
        "rmse_m_median": _pct([p["rmse_m"] for p in per], 50),
        "db_to_pcrb_median": _pct([p["db_to_pcrb"] for p in per], 50),
        "db_to_pcrb_p90": _pct([p["db_to_pcrb"] for p in per], 90),
        "db_to_kalman_median": _pct([p.get("db_to_kalman") for p in per], 50),
        "db_to_kalman_worst": _pct([p.get("db_to_kalman") for p in per], 100),
        "db_to_pf_median": _pct([p.get("db_to_pf") for p in per], 50),
        "db_to_pf_worst": _pct([p.get("db_to_pf") for p in per], 100),
        "nees_over_dim_median": _pct(nees_ratio, 50),
        "nees_in_band_share": (float(np.mean([NEES_BAND[0] <= x <= NEES_BAND[1]
                                              for x in nees_ratio])) if nees_ratio else None),
        "within_2sigma_mean": _nanmean(cover), "within_2sigma_expected": _nanmean(expect),
        "diverged_runs": int(sum(r["diverged"] for r in rows)),
        "diverged_scenes": int(sum(p["diverged"] > 0 for p in per)),
        "capture_epoch_median": _pct(caught, 50),
        "capture_rate": len(caught) / len(caps) if caps else None,
        "cpu_ms_p50": _pct([r.get("cpu_ms_p50") for r in rows], 50),
        "crashed_runs": int(sum("error" in r for r in rows)),
    }


def pf_check_summary(scenes: list[dict]) -> dict | None:
    """pf (default particles) against pf with --pf-particles on the same runs."""
    dbs = []
    for s in scenes:
        chk = s.get("pf_check")
        if chk:
            n = len(chk["runs"])
            dbs.append(_db(_scene_rmse(s["runs"]["pf"], n), _scene_rmse(chk["runs"], n)))
    dbs = [d for d in dbs if d is not None]
    if not dbs:
        return None
    return {"scenes": len(dbs), "particles": scenes[0].get("pf_check", {}).get("particles"),
            "db_median": _pct(dbs, 50), "db_worst": max(dbs, key=abs)}


def _f(x, fmt: str = "{:.3f}") -> str:
    return "-" if x is None else fmt.format(x)


HEADER = ("| family | estimator | scenes | RMSE m (median) | dB to PCRB (median / p90) | "
          "dB to kalman (median / worst) | dB to pf (median / worst) | NEES/dim (median) | "
          "NEES in band | 2-sigma cover (chi2) | diverged runs (scenes) | capture epoch "
          "(rate) | CPU ms/epoch |\n" + "|---" * 13 + "|")


def table_rows(family: str, summaries: dict) -> list[str]:
    rows = []
    for name, m in summaries.items():
        if m is None:
            continue
        pct = "{:.0%}"
        rows.append(
            f"| {family} | {name} | {m['scenes']} | {_f(m['rmse_m_median'])} | "
            f"{_f(m['db_to_pcrb_median'], '{:+.1f}')} / {_f(m['db_to_pcrb_p90'], '{:+.1f}')} | "
            f"{_f(m['db_to_kalman_median'], '{:+.1f}')} / "
            f"{_f(m['db_to_kalman_worst'], '{:+.1f}')} | "
            f"{_f(m['db_to_pf_median'], '{:+.1f}')} / {_f(m['db_to_pf_worst'], '{:+.1f}')} | "
            f"{_f(m['nees_over_dim_median'], '{:.2f}')} | {_f(m['nees_in_band_share'], pct)} | "
            f"{_f(m['within_2sigma_mean'], pct)} ({_f(m['within_2sigma_expected'], pct)}) | "
            f"{m['diverged_runs']}/{m['runs']} ({m['diverged_scenes']})"
            f"{f', {c} crashed' if (c := m['crashed_runs']) else ''} | "
            f"{_f(m['capture_epoch_median'], '{:.0f}')} ({_f(m['capture_rate'], pct)}) | "
            f"{_f(m['cpu_ms_p50'], '{:.1f}')} |")
    return rows


def report(scenes: list[dict], estimators: list[str]) -> tuple[dict, list[str]]:
    """Summaries by family (and over all scenes) and the markdown table."""
    fams = list(dict.fromkeys(s["family"] for s in scenes))
    out, lines = {}, [HEADER]
    for fam in [*fams, "all"]:
        group = scenes if fam == "all" else [s for s in scenes if s["family"] == fam]
        out[fam] = {n: family_summary(group, n) for n in estimators}
        lines += table_rows(fam, out[fam])
    return out, lines


# --------------------------------------------------------------------------- figure


def figure(scenes: list[dict], estimators: list[str], path: Path) -> None:
    """Per family: boxes over scenes of dB to the PCRB and NEES / dimension, one box per
    estimator (NEES: log scale, the band [0.7, 1.5] shaded)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = list(dict.fromkeys(s["family"] for s in scenes))
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 1.6 * len(fams) + 2), 8), sharex=True)
    width = 0.8 / max(len(estimators), 1)
    for k, name in enumerate(estimators):
        db, nees, pos = [], [], []
        for i, fam in enumerate(fams):
            group = [s for s in scenes if s["family"] == fam and name in s["runs"]]
            per = [scene_summary(s, name) for s in group]
            db.append([p["db_to_pcrb"] for p in per if p["db_to_pcrb"] is not None])
            nees.append([p["nees_mean"] / s["dimension"] for p, s in zip(per, group,
                                                                          strict=True)
                         if p["nees_mean"] is not None])
            pos.append(i + (k - (len(estimators) - 1) / 2) * width)
        color = get(name).color
        for ax, data in ((axes[0], db), (axes[1], nees)):
            keep = [(p, d) for p, d in zip(pos, data, strict=True) if d]
            if not keep:
                continue
            bp = ax.boxplot([d for _, d in keep], positions=[p for p, _ in keep],
                            widths=0.9 * width, patch_artist=True, manage_ticks=False)
            for b in bp["boxes"]:
                b.set_facecolor(color)
                b.set_alpha(0.6)
            for p, d in keep:  # every scene, jittered across its box
                x = p + 0.3 * width * (np.random.default_rng(0).random(len(d)) - 0.5)
                ax.plot(x, d, ".", color=color, ms=3, alpha=0.7)
        axes[0].plot([], [], color=color, lw=6, alpha=0.6, label=name)
    axes[0].set_ylabel("dB to the PCRB (per scene)")
    axes[0].axhline(0.0, color="k", lw=0.8)
    axes[0].legend(fontsize=8)
    axes[1].set_yscale("log")
    axes[1].axhspan(*NEES_BAND, color="g", alpha=0.15, label="goal [0.7, 1.5]")
    axes[1].axhline(1.0, color="k", lw=0.8)
    axes[1].set_ylabel("mean NEES / dimension (per scene)")
    axes[1].legend(fontsize=8)
    axes[1].set_xticks(range(len(fams)), fams)
    n = len(scenes)
    axes[0].set_title(f"generalization: {n} scenes, "
                      f"{max((len(r) for s in scenes for r in s['runs'].values()), default=0)}"
                      " runs each")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- main


def tasks_for(args) -> list[dict]:
    base = {"estimators": args.estimators, "runs": args.runs, "epochs": args.epochs,
            "overrides": args.set}
    if args.bundled:
        return [{**base, "kind": "bundled", "family": name, "seed": None}
                for name in bundled_scenarios()]
    seeds = TUNING_SEEDS if args.seeds == "tuning" else EVAL_SEEDS
    fams = args.family or list(FAMILIES)
    out = [{**base, "kind": "generated", "family": f, "seed": seeds[i]}
           for i in range(args.scenes) for f in fams]  # interleaved: a cut run stays even
    return out


def run_all(tasks: list[dict], workers: int, deadline: float | None, json_out: Path | None,
            pf_particles: int | None, pf_check: int) -> list[dict]:
    """Every scene, with progress on stderr and the JSON rewritten as scenes finish."""
    checked = 0
    for t in tasks:  # the pf check on the first pf_check tasks (paper noise decides later)
        if pf_particles and checked < pf_check:
            t["pf_particles"] = pf_particles
            checked += 1
    done: list[dict] = []
    t0 = time.time()

    def finished(res: dict) -> None:
        done.append(res)
        el = time.time() - t0
        eta = el / len(done) * (len(tasks) - len(done))
        print(f"[{len(done)}/{len(tasks)}] {res['name']} ({res['wall_s']:.0f} s; elapsed "
              f"{el / 60:.1f} min, eta {eta / 60:.1f} min)", file=sys.stderr, flush=True)
        if json_out is not None and (len(done) % 5 == 0 or len(done) == len(tasks)):
            write_json(json_out, done, tasks[0]["estimators"], partial=True)

    if workers <= 1:
        for t in tasks:
            if deadline is not None and time.time() > deadline:
                print("time budget reached: stopping", file=sys.stderr)
                break
            finished(run_scene(t))
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futs = {pool.submit(run_scene, t) for t in tasks}
            try:
                for f in as_completed(futs):
                    finished(f.result())
                    if deadline is not None and time.time() > deadline:
                        print("time budget reached: cancelling the rest", file=sys.stderr)
                        break
            finally:  # also on an error: the pool's exit would otherwise run every
                for g in futs:  # scene left before the error surfaces
                    g.cancel()
    order = {(t["family"], t["seed"]): i for i, t in enumerate(tasks)}
    return sorted(done, key=lambda s: order[(s["family"], s["scene_seed"])])


def write_json(path: Path, scenes: list[dict], estimators: list[str], partial: bool = False
               ) -> dict:
    summary, _ = report(scenes, estimators)
    data = {"estimators": estimators, "scenes_done": len(scenes), "partial": partial,
            "divergence": {"median_factor": DIVERGE_MEDIAN, "pcrb_factor": DIVERGE_PCRB},
            "nees_band": NEES_BAND, "summary": summary, "pf_check": pf_check_summary(scenes),
            "scenes": scenes}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, allow_nan=False, default=_json_default))
    return data


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o))


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--estimators", default=",".join(ESTIMATORS))
    ap.add_argument("--seeds", choices=("eval", "tuning"), default="eval")
    ap.add_argument("--family", action="append", choices=FAMILIES,
                    help="only this family (repeatable; default: every one)")
    ap.add_argument("--scenes", type=int, default=34, help="scenes per family")
    ap.add_argument("--runs", type=int, default=3, help="paired runs per scene and estimator")
    ap.add_argument("--epochs", type=int, default=None, help="cap every scene's epochs")
    ap.add_argument("--quick", action="store_true",
                    help="fast iteration: 2 scenes per family, 2 runs, at most 40 epochs")
    ap.add_argument("--bundled", action="store_true",
                    help="every bundled scenario instead of generated scenes")
    ap.add_argument("--pf-particles", type=int, default=None,
                    help="rerun pf with this many particles (the convergence check)")
    ap.add_argument("--pf-check", type=int, default=6,
                    help="scenes of the pf check (the first ones with paper noise)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a field of every scene, e.g. estimator.map.gate=9")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="stop starting scenes after this long; report what is done")
    ap.add_argument("--json", type=Path, default=ROOT / "docs" / "results" / "generalize.json")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "results" / "generalize.png")
    ap.add_argument("--table", type=Path, default=None, help="also write the markdown table")
    ap.add_argument("--report", type=Path, default=None, metavar="JSON",
                    help="only print the table and draw the figure of an earlier --json")
    args = ap.parse_args(argv)
    args.estimators = [e.strip() for e in args.estimators.split(",") if e.strip()]
    for e in args.estimators:
        get(e)
    if args.quick:
        args.scenes, args.runs = min(args.scenes, 2), min(args.runs, 2)
        args.epochs = min(args.epochs or 40, 40)
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.report is not None:
        old = json.loads(args.report.read_text())
        return finish(args, old["scenes"], old["estimators"])
    tasks = tasks_for(args)
    deadline = None if args.max_minutes is None else time.time() + 60 * args.max_minutes
    print(f"{len(tasks)} scenes x {args.runs} runs x {', '.join(args.estimators)} "
          f"({args.workers} workers)", file=sys.stderr)
    scenes = run_all(tasks, args.workers, deadline, args.json, args.pf_particles,
                     args.pf_check)
    write_json(args.json, scenes, args.estimators)
    return finish(args, scenes, args.estimators)


def finish(args, scenes: list[dict], estimators: list[str]) -> int:
    """The table (stdout, `--table`), the pf check and the figure."""
    _, lines = report(scenes, estimators)
    print("\n".join(lines))
    chk = pf_check_summary(scenes)
    if chk:
        print(f"pf check: pf against pf({chk['particles']} particles) on {chk['scenes']} "
              f"scenes: median {chk['db_median']:+.2f} dB, worst {chk['db_worst']:+.2f} dB")
    figure(scenes, estimators, args.figure)
    print(f"json: {args.report or args.json}\nfigure: {args.figure}")
    if args.table:
        args.table.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
