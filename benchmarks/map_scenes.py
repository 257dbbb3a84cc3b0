"""map against kalman (and optionally pf) on named scenes: accuracy, consistency, divergence.

The scenes are bundled scenarios or TOML files (the map branch's test scenes of issue 14
live in tests/data/map/); each is run over paired seeds, and per scene the table gives the
target RMSE (all runs pooled), the median per-run RMSE, the divergences (a run whose RMSE
is above 3x the scene's median run), the mean NEES of the target position over the
dimension, the share of epochs inside the 2-sigma ellipsoid beside its chi-square value,
dB against kalman, and the filter's cost per epoch (thread CPU, p50).

    python benchmarks/map_scenes.py --runs 20 tests/data/map/hall3d-12.toml
    python benchmarks/map_scenes.py --runs 10 --estimators map,kalman,pf example1 hall3d
    python benchmarks/map_scenes.py --runs 20 --override navigation.law=intercept \
        tests/data/map/hall3d-12.toml

--json PATH writes the per-run numbers (seed, RMSE, NEES mean, coverage) as well.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy import stats

from toatrack.scenario import load_scenario
from toatrack.simulator import monte_carlo


def _per_run(trace, dim: int, skip: int) -> dict:
    err2 = trace.target_sq_err[skip:]
    nees = np.full(len(err2), np.nan)
    truth = trace.truth_target[skip:]
    for k, e in enumerate(trace.estimates[skip:]):
        if e.position_cov is None:
            continue
        d = np.asarray(e.position, float) - truth[k]
        try:
            nees[k] = float(d @ np.linalg.solve(np.asarray(e.position_cov, float), d))
        except np.linalg.LinAlgError:
            pass
    cpu = [e.timings.get("filter_cpu", 0.0) + e.timings.get("sdp_cpu", 0.0)
           if e.timings else e.solve_s for e in trace.estimates]
    rej: dict[str, int] = {}
    for e in trace.estimates:
        for k, n in (e.rejected or {}).items():
            rej[k] = rej.get(k, 0) + int(n)
    return {"seed": trace.seed, "rmse": float(np.sqrt(np.mean(err2))),
            "sq": err2.tolist(), "nees": nees.tolist(), "cpu_ms": 1e3 * float(np.median(cpu)),
            "rejected": rej}


def _summary(runs: list[dict], dim: int) -> dict:
    sq = np.concatenate([r["sq"] for r in runs])
    nees = np.concatenate([r["nees"] for r in runs])
    per = np.array([r["rmse"] for r in runs])
    med = float(np.median(per))
    ok = nees[np.isfinite(nees)]
    return {
        "rmse": float(np.sqrt(np.mean(sq))), "median_run": med,
        "divergences": int(np.sum(per > 3.0 * med)),
        "worst_run": float(per.max()),
        "nees_per_dim": float(ok.mean() / dim) if ok.size else math.nan,
        "nees_median_per_dim": float(np.median(ok) / dim) if ok.size else math.nan,
        "cover2": float(np.mean(ok <= 4.0)) if ok.size else math.nan,
        "cover2_expected": float(stats.chi2.cdf(4.0, dim)),
        "cpu_ms": float(np.median([r["cpu_ms"] for r in runs])),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--estimators", default="map,kalman")
    ap.add_argument("--override", action="append", default=[])
    ap.add_argument("--skip", type=int, default=0, help="epochs left out of the scores")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    names = a.estimators.split(",")
    out: dict = {}
    print("| scene | estimator | RMSE m | median run | div | worst | NEES/m | "
          "NEES med/m | 2-sigma % (chi2) | dB vs kalman | CPU ms p50 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for scene in a.scenes:
        sc = load_scenario(scene, a.override)
        t0 = time.perf_counter()
        done = [0]

        def tick(n: int, scene: str = scene, done: list = done, t0: float = t0) -> None:
            done[0] += n
            print(f"  {scene}: {done[0]}/{a.runs * len(names)} runs "
                  f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

        mc = monte_carlo(sc, names, runs=a.runs, seed=a.seed, workers=a.workers,
                         progress=tick)
        runs = {k: [_per_run(t, sc.dimension, a.skip) for t in v] for k, v in mc.items()}
        summ = {k: _summary(v, sc.dimension) for k, v in runs.items()}
        out[sc.name] = {"summary": summ, "runs": {k: [{x: r[x] for x in
                        ("seed", "rmse", "cpu_ms", "rejected")} |
                        {"nees_mean": float(np.nanmean(r["nees"]))} for r in v]
                        for k, v in runs.items()}}
        ref = summ.get("kalman", {}).get("rmse")
        for k, s in summ.items():
            db = 20 * math.log10(s["rmse"] / ref) if ref else math.nan
            print(f"| {sc.name} | {k} | {s['rmse']:.3f} | {s['median_run']:.3f} | "
                  f"{s['divergences']} | {s['worst_run']:.2f} | {s['nees_per_dim']:.2f} | "
                  f"{s['nees_median_per_dim']:.2f} | {100 * s['cover2']:.1f} "
                  f"({100 * s['cover2_expected']:.1f}) | {db:+.1f} | {s['cpu_ms']:.2f} |",
                  flush=True)
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
