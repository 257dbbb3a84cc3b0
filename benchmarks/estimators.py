"""Per-epoch compute time of every estimator, and the share of it spent inside Clarabel.

    python benchmarks/estimators.py                 # the README table (about 3 minutes)
    python benchmarks/estimators.py --epochs 30 --estimators wmma

Cases: Example 1 (N = 15 anchors) with 1 and 2 mobile sensors, and N = 50 and N = 200
anchors (uniform in [-20, 20]^2, fixed seed) with 1 mobile. Each case runs the offline
closed loop for --epochs epochs and drops the first --warmup (problem compilation).
"solve" is the estimator's wall time for one epoch (Estimate.solve_s: building the
parameters, every solve, the fallback logic); "in Clarabel" is Clarabel's own solve time
(cvxpy's solver_stats.solve_time) as a share of it. One process, one core.
"""

from __future__ import annotations

import argparse
import copy
import os
import platform
import sys
import time

import numpy as np

from toatrack.estimators import ESTIMATOR_NAMES, for_scenario
from toatrack.scenario import load_scenario, parse_scenario
from toatrack.simulator import resolve_kalman, simulate_run


def case(n_anchors: int | None, n_mobiles: int):
    sc = load_scenario("example1")
    raw = copy.deepcopy(sc.raw)
    if n_anchors is not None:
        rng = np.random.default_rng(12345)
        raw["anchors"]["positions"] = rng.uniform(-20, 20, size=(n_anchors, 2)).round(2).tolist()
    if n_mobiles == 2:
        raw["mobiles"].append({"start": [14.0, -16.0], "max_speed": 0.8})
    return parse_scenario(raw, source=sc.source)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--epochs", type=int, default=60)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--estimators", default=",".join(ESTIMATOR_NAMES))
    args = p.parse_args(argv)
    names = [n for n in args.estimators.split(",") if n]
    cases = [("N=15, M=1 (Example 1)", None, 1), ("N=15, M=2", None, 2),
             ("N=50, M=1", 50, 1), ("N=200, M=1", 200, 1)]
    print(f"python {platform.python_version()}, {platform.machine()}, "
          f"{os.cpu_count()} cores; {args.epochs} epochs per case, first {args.warmup} dropped",
          file=sys.stderr)
    rows = []
    for label, n, m in cases:
        sc = resolve_kalman(case(n, m), names)
        for name in names:
            t0 = time.perf_counter()
            est = for_scenario(sc, name)
            trace = simulate_run(sc, name, seed=0, estimator=est, epochs=args.epochs)
            solve = trace.solve_s[args.warmup:]
            solver = trace.solver_s[args.warmup:]
            share = solver.sum() / solve.sum() if solve.sum() > 0 else 0.0
            rows.append((label, name, np.percentile(solve, 50) * 1e3,
                         np.percentile(solve, 95) * 1e3, 100 * share,
                         1.0 / max(np.mean(solve), 1e-9)))
            print(f"  {label:24s} {name:14s} done in {time.perf_counter() - t0:5.1f} s",
                  file=sys.stderr)
    print("| case | estimator | solve p50 ms | solve p95 ms | in Clarabel | epochs/s |")
    print("|---|---|---:|---:|---:|---:|")
    for label, name, p50, p95, share, rate in rows:
        print(f"| {label} | {name} | {p50:.2f} | {p95:.2f} | {share:.0f} % | {rate:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
