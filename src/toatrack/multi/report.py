"""`toatrack simulate` on a multi-target scenario: paired Monte Carlo of the trackers, a
table on stdout, the JSON (GOSPA, swaps, cardinality, hypotheses, pursuit).

    toatrack simulate multi4 --runs 20 --estimators gnn,static --json out.json

Tracker names: `gnn`, `jpda` (the bank with that associator), `ids` (the bank on the same
scenario with every target tagged: the reference "given the ids"), `static` (the
static-fusion + GNN baseline). Default: the scenario's associator.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..scenario import Scenario
from .settings import BankSettings, bank_settings
from .simulator import MultiTrace, score_multi, simulate_multi, summarize_multi

TRACKERS = ("gnn", "jpda", "ids", "static")


def variant(sc: Scenario, name: str) -> tuple[Scenario, str, BankSettings | None]:
    """(scenario, tracker kind, bank settings) of tracker `name`."""
    if name not in TRACKERS:
        raise ValueError(f"unknown multi-target tracker {name!r}; choose from "
                         f"{', '.join(TRACKERS)}")
    if name == "static":
        return sc, "static", None
    if name == "ids":
        sc = sc.with_overrides([f"targets.{k}.tagged=true" for k in range(len(sc.targets))])
        return sc, "bank", bank_settings(sc)
    return sc, "bank", bank_settings(sc, associator=name)


def run_study(sc: Scenario, trackers: Sequence[str], runs: int, seed: int,
              pursuit: str = "assign", progress: Callable[[int], None] | None = None,
              keep: bool = False) -> tuple[dict[str, dict], dict[str, list[MultiTrace]]]:
    """Paired runs (seed .. seed + runs - 1) of every tracker, run by run (each seed's
    trackers side by side); {tracker: summary}, and the traces if `keep`."""
    from ..estimators.registry import resolved

    sc = resolved(sc, ["map"])
    variants = {n: variant(sc, n) for n in trackers}
    scores: dict[str, list] = {n: [] for n in trackers}
    traces: dict[str, list[MultiTrace]] = {n: [] for n in trackers}
    for r in range(runs):
        for n, (vsc, kind, settings) in variants.items():
            tr = simulate_multi(vsc, kind, seed + r, settings, pursuit)
            scores[n].append(score_multi(tr, sc.multi.gospa_cutoff, sc.navigation.capture_radius))
            if keep:
                traces[n].append(tr)
            if progress:
                progress(1)
    return {n: summarize_multi(s, sc.epochs) for n, s in scores.items()}, traces


def print_table(summaries: dict[str, dict], runs: int, seed: int) -> None:
    print(f"{runs} paired runs from seed {seed}")
    head = ("tracker", "GOSPA m", "loc RMSE m", "card err", "runs w/o swap", "hyp/epoch",
            "assoc ms p50", "capture all")
    rows = []
    for n, s in summaries.items():
        cap = s["capture_all_epoch_mean"]
        rows.append((n, f"{s['gospa_mean_m']:.3f}", _f(s["localisation_rmse_m"]),
                     f"{s['cardinality_error_mean']:.3f}", f"{s['runs_without_swap']:.2f}",
                     f"{s['hypotheses_per_epoch']:.0f}", _f(s["association_ms_p50"], 2),
                     "-" if cap is None else f"{cap:.1f}"))
    w = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(r)))


def _f(x: float | None, nd: int = 3) -> str:
    return "-" if x is None else f"{x:.{nd}f}"


def cmd_simulate(args: Any, sc: Scenario) -> int:
    """`toatrack simulate` of a scenario with [[targets]] (cli.py hands it over)."""
    from tqdm import tqdm

    if args.rrd or args.plot:
        print("toatrack simulate: --rrd and --plot of multi-target runs come with the "
              "distributed phase (issue 18.5); benchmarks/multitarget.py draws the figures",
              file=sys.stderr)
        return 2
    names = [n.strip() for n in (args.estimators or bank_settings(sc).associator).split(",")
             if n.strip()]
    try:
        [variant(sc, n) for n in names]
    except ValueError as exc:
        print(f"toatrack: {exc}", file=sys.stderr)
        return 2
    seed = sc.seed if args.seed is None else args.seed
    t0 = time.perf_counter()
    with tqdm(total=args.runs * len(names), desc=f"simulate {sc.name}", unit="run",
              file=sys.stderr, dynamic_ncols=True) as bar:
        summaries, _ = run_study(sc, names, args.runs, seed, progress=bar.update)
    print_table(summaries, args.runs, seed)
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    if args.json:
        out = {"scenario": sc.name, "source": sc.source, "overrides": args.set,
               "epochs": sc.epochs, "runs": args.runs, "seed": seed, "multi_target": True,
               "targets": len(sc.targets), "gospa": {"p": 2, "alpha": 2,
                                                     "cutoff_m": sc.multi.gospa_cutoff},
               "trackers": summaries}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2, allow_nan=False))
        print(f"metrics: {args.json}")
    return 0
