"""Issue 18's multi-target study: every goal measured side by side, paired seeds.

    python benchmarks/multitarget.py all --runs 100          # the table of docs/multitarget.md
    python benchmarks/multitarget.py tracking --runs 100 --static-runs 100
    python benchmarks/multitarget.py scale | onetarget | pursuit | assignment

Cases (seeds 0 .. runs-1 are the evaluation seeds; the bank's settings were chosen on seeds
100-199):
* tracking: the bundled `multi4` without its pursuers (4 anonymous emitters, 8 anchors, Pd
  0.95, 1-2 false TOAs per anchor per epoch): the bank without ids (gnn, jpda), the same bank
  given the ids (every target tagged), the static-fusion + GNN baseline; GOSPA, swaps,
  cardinality error, hypotheses per epoch;
* scale: 10 anonymous emitters: association (and birth) CPU time per epoch;
* onetarget: example1 through the bank against the single-target simulator: estimates
  equal, and the bank's own CPU time per epoch over the tracker's step;
* pursuit: `multi4` with its 4 pursuers: the assignment policy against nearest-pursuer,
  epochs to capture all four, mean trace of the tracks' position covariance;
* assignment: CPU time of one 10 x 10 assignment (costs + linear_sum_assignment).

Writes docs/results/multitarget/<case>.json and the figures next to them. Speed is CPU time
(thread or process), since the machine is shared; ratios are measured in one run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "results" / "multitarget"
sys.path.insert(0, str(ROOT / "src"))

from toatrack.estimators.registry import resolved  # noqa: E402
from toatrack.multi.report import print_table, run_study  # noqa: E402
from toatrack.scenario import load_scenario  # noqa: E402


def _bar(total: int, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="run", file=sys.stderr, dynamic_ncols=True)


def _write(name: str, data: dict) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"{name}.json").write_text(json.dumps(data, indent=2, allow_nan=False))
    print(f"wrote {OUT / (name + '.json')}")


# --------------------------------------------------------------------------- tracking


def tracking(runs: int, static_runs: int, overrides: list[str], seed: int = 0) -> dict:
    sc = load_scenario("multi4", ["mobiles=[]", *overrides])
    with _bar(runs * 3 + static_runs, "tracking") as bar:
        summ, traces = run_study(sc, ["ids", "gnn", "jpda"], runs, seed,
                                 progress=bar.update, keep=False)
        if static_runs:
            st, _ = run_study(sc, ["static"], static_runs, seed, progress=bar.update)
            summ.update(st)
    print_table(summ, runs, seed)
    ids, gnn = summ["ids"], summ["gnn"]
    goals = {
        "gospa_ratio_to_ids": gnn["gospa_mean_m"] / ids["gospa_mean_m"],
        "runs_without_swap": gnn["runs_without_swap"],
        "cardinality_error": gnn["cardinality_error_mean"],
    }
    if "static" in summ:
        # paired: the bank's mean over the seeds the baseline ran on
        g = np.array(gnn["gospa_run_means_m"][:static_runs]).mean()
        goals["gospa_reduction_vs_static"] = 1.0 - g / summ["static"]["gospa_mean_m"]
        goals["hypotheses_ratio_static_to_bank"] = (summ["static"]["hypotheses_per_epoch"]
                                                    / gnn["hypotheses_per_epoch"])
    out = {"scenario": "multi4", "overrides": ["mobiles=[]", *overrides], "runs": runs,
           "static_runs": static_runs, "seed": seed, "trackers": summ, "goals": goals}
    _figure_tracking(summ, sc.epochs)
    return out


def _figure_tracking(summ: dict, epochs: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    labels = {"ids": "bank, given the ids", "gnn": "bank, no ids (gnn)",
              "jpda": "bank, no ids (jpda)", "static": "static fusion + GNN"}
    for n, s in summ.items():
        ax[0].plot(range(epochs), s["gospa_by_epoch_m"], label=labels.get(n, n))
        ax[1].hist(s["gospa_run_means_m"], bins=20, alpha=0.5, label=labels.get(n, n))
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("GOSPA (m), mean over runs")
    ax[0].set_yscale("log")
    ax[0].legend()
    ax[1].set_xlabel("run mean GOSPA (m)")
    ax[1].set_ylabel("runs")
    fig.tight_layout()
    fig.savefig(OUT / "gospa.png", dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- scale


def _ten_targets() -> list[str]:
    rng = np.random.default_rng(18)
    items = []
    for _k in range(10):
        start = rng.uniform(-14, 14, 2)
        heading = float(rng.uniform(-math.pi, math.pi))
        path = (f"{{trajectory=\"sinusoid\", start=[{start[0]:.2f}, {start[1]:.2f}], "
                f"heading={heading:.3f}, speed=0.3, amplitude=2.0, wavelength=20.0}}")
        items.append(f"{{tagged=false, path={path}}}")
    return [f"targets=[{', '.join(items)}]"]


def scale(runs: int, epochs: int = 30) -> dict:
    sc = load_scenario("multi4", ["mobiles=[]", f"epochs={epochs}", *_ten_targets()])
    with _bar(runs * 2, "scale (10 emitters)") as bar:
        summ, _ = run_study(sc, ["gnn", "jpda"], runs, 0, progress=bar.update)
    print_table(summ, runs, 0)
    return {"targets": 10, "epochs": epochs, "runs": runs, "trackers": summ,
            "goals": {"association_cpu_ms_p50": summ["gnn"]["association_cpu_ms_p50"]}}


# --------------------------------------------------------------------------- one target


def onetarget(runs: int) -> dict:
    from toatrack.estimators.map_tracker import MapTracker
    from toatrack.multi import bank as bank_mod
    from toatrack.multi.simulator import simulate_multi
    from toatrack.simulator import simulate_run

    sc = resolved(load_scenario("example1"), ["map"])
    inner = {"t": 0.0}
    orig_step = MapTracker.step

    def timed(self, *a, **k):
        c = time.thread_time()
        try:
            return orig_step(self, *a, **k)
        finally:
            inner["t"] += time.thread_time() - c

    orig_bank = bank_mod.TrackerBank.step
    outer = {"t": 0.0}

    def timed_bank(self, *a, **k):
        c = time.thread_time()
        try:
            return orig_bank(self, *a, **k)
        finally:
            outer["t"] += time.thread_time() - c

    equal = epochs = 0
    single_cpu = multi_cpu = 0.0
    overhead = []
    MapTracker.step = timed
    bank_mod.TrackerBank.step = timed_bank
    try:
        with _bar(runs, "one target") as bar:
            for r in range(runs):
                order = (0, 1) if r % 2 == 0 else (1, 0)
                res = {}
                for which in order:
                    inner["t"] = outer["t"] = 0.0
                    c = time.process_time()
                    if which == 0:
                        res[0] = simulate_run(sc, "map", seed=r)
                        single_cpu += time.process_time() - c
                    else:
                        res[1] = simulate_multi(sc, seed=r)
                        multi_cpu += time.process_time() - c
                        overhead.append((outer["t"] - inner["t"]) / inner["t"])
                for ea, mb in zip(res[0].estimates, res[1].estimates, strict=True):
                    eb = mb.tracks[0].estimate
                    epochs += 1
                    equal += int(np.array_equal(ea.position, eb.position) and all(
                        np.array_equal(ea.mobiles[k], eb.mobiles[k]) for k in ea.mobiles)
                        and ea.status == eb.status)
                bar.update(1)
    finally:
        MapTracker.step = orig_step
        bank_mod.TrackerBank.step = orig_bank
    out = {"scenario": "example1", "runs": runs, "epochs_compared": epochs,
           "epochs_bit_for_bit": equal,
           "bank_overhead_over_tracker_step": float(np.median(overhead)),
           "bank_overhead_range": [float(np.min(overhead)), float(np.max(overhead))],
           "closed_loop_cpu_ratio": multi_cpu / single_cpu}
    print(json.dumps(out, indent=2))
    return out


# --------------------------------------------------------------------------- pursuit


def pursuit(runs: int, epochs: int, overrides: list[str]) -> dict:
    sc = load_scenario("multi4", [f"epochs={epochs}", *overrides])
    out = {}
    with _bar(2 * runs, "pursuit") as bar:
        for policy in ("assign", "nearest"):
            s, _ = run_study(sc, ["gnn"], runs, 0, pursuit=policy, progress=bar.update)
            out[policy] = s["gnn"]
    a, n = out["assign"], out["nearest"]
    goals = {"capture_all_ratio": a["capture_all_epoch_censored_mean"]
             / n["capture_all_epoch_censored_mean"],
             "cov_trace_ratio": a["cov_trace_mean_m2"] / n["cov_trace_mean_m2"]}
    for p, s in out.items():
        cap = s["capture_all_epoch_censored_mean"]
        print(f"{p:8s} capture all (censored at {epochs}) {cap:.1f}"
              f"  rate {s['capture_all_rate']:.2f}  cov trace {s['cov_trace_mean_m2']:.4f} m^2"
              f"  GOSPA {s['gospa_mean_m']:.3f}")
    return {"scenario": "multi4", "epochs": epochs, "runs": runs, "overrides": overrides,
            "policies": out, "goals": goals}


def assignment(calls: int = 500) -> dict:
    from toatrack.model import Estimate
    from toatrack.multi.pursuit import Pursuit
    from toatrack.multi.tracks import TrackEstimate

    one = "{start=[0.0, 0.0], max_speed=0.8}"
    sc = load_scenario("multi4", [f"mobiles=[{', '.join([one] * 10)}]"])
    p = Pursuit(sc)
    rng = np.random.default_rng(1)
    cpu = []
    for _ in range(calls):
        tracks = [TrackEstimate(k, Estimate(0, rng.uniform(-15, 15, 2), rng.normal(0, .3, 2), {},
                                            "map", position_cov=np.diag(rng.uniform(.01, 1, 2))),
                                1.0, True, False, 8) for k in range(10)]
        z = rng.uniform(-18, 18, (10, 2))
        c = time.thread_time()
        p.assign(z, tracks)
        cpu.append(time.thread_time() - c)
    out = {"size": "10 x 10", "calls": calls, "cpu_ms_p50": 1e3 * float(np.median(cpu)),
           "cpu_ms_p95": 1e3 * float(np.percentile(cpu, 95))}
    print(json.dumps(out))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("case", choices=["all", "tracking", "scale", "onetarget", "pursuit",
                                     "assignment"])
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--static-runs", type=int, default=None,
                    help="runs of the static-fusion baseline (default --runs)")
    ap.add_argument("--scale-runs", type=int, default=5)
    ap.add_argument("--onetarget-runs", type=int, default=10)
    ap.add_argument("--pursuit-runs", type=int, default=None, help="default --runs")
    ap.add_argument("--pursuit-epochs", type=int, default=100)
    ap.add_argument("--set", action="append", default=[], help="scenario override (tracking)")
    a = ap.parse_args(argv)
    cases = [a.case] if a.case != "all" else ["tracking", "scale", "onetarget", "pursuit",
                                                "assignment"]
    for case in cases:
        if case == "tracking":
            _write("tracking", tracking(a.runs, a.runs if a.static_runs is None
                                        else a.static_runs, a.set))
        elif case == "scale":
            _write("scale", scale(a.scale_runs))
        elif case == "onetarget":
            _write("onetarget", onetarget(a.onetarget_runs))
        elif case == "pursuit":
            _write("pursuit", pursuit(a.pursuit_runs or a.runs, a.pursuit_epochs, []))
        else:
            _write("assignment", assignment())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
