"""Markdown tables for docs/reproduction.md from the JSON that scripts/reproduce.sh wrote.

    python scripts/reproduction_tables.py [docs/results]

Every number in the report's tables comes from here, so the report and the commands agree.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from toatrack.cli import _fmt as f


def db(a, b):
    """20 log10(a / b): how many dB a's RMSE is above b's."""
    if not a or not b:
        return "-"
    return f"{20 * math.log10(a / b):+.2f}"


def simulate_table(path: Path, title: str) -> str:
    d = json.loads(path.read_text())
    blocks = d["estimators"]
    keep = any("range_rms_error_m" in b for b in blocks.values())
    ref = blocks.get("kalman", {}).get("target_rmse_m")
    head = ["estimator", "target RMSE m", "vs kalman dB", "mobile RMSE m",
            *(["range error m"] if keep else ["capture epoch", "capture rate"]),
            "final range m", "PCRB m", "solve p50 ms"]
    rows = [f"**{title}**: `{d['scenario']}`, {d['runs']} runs (seeds {d['seed']}.."
            f"{d['seed'] + d['runs'] - 1}), {d['epochs']} epochs"
            + (f", overrides {', '.join(d['overrides'])}" if d.get("overrides") else "")
            + (f", Kalman q = {d['kalman_process_noise']:.4g} m^2/s^3"
               if d.get("kalman_process_noise") else ""),
            "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, b in blocks.items():
        mode = ([f(b.get("range_rms_error_m"))] if keep else
                [f(b["capture_epoch"]),
                 "-" if b.get("capture_rate") is None else f"{100 * b['capture_rate']:.0f} %"])
        pc = f(b.get("pcrb_rmse_m"))
        if b.get("pcrb_measurements") == "anchors+phi":
            pc += " (+phi)"
        rows.append("| " + " | ".join([name, f(b["target_rmse_m"]),
                                       db(b["target_rmse_m"], ref), f(b["mobile_rmse_m"]),
                                       *mode, f(b["final_range_m"], 2), pc,
                                       f(b["solve_ms_p50"], 2)]) + " |")
    return "\n".join(rows)


def sweep_table(path: Path) -> str:
    d = json.loads(path.read_text())
    names = list(d["target_rmse_m"])
    head = [d["param"], *names, "PCRB", *(f"{n} vs kalman dB" for n in names if n != "kalman")]
    rows = [f"**Fig. 5**: `{d['scenario']}`, {d['runs']} runs per point (seeds {d['seed']}.."
            f"{d['seed'] + d['runs'] - 1})", "",
            "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, v in enumerate(d["values"]):
        k = d["target_rmse_m"].get("kalman", [None] * len(d["values"]))[i]
        cells = [str(v), *(f(d["target_rmse_m"][n][i]) for n in names), f(d["pcrb_rmse_m"][i]),
                 *(db(d["target_rmse_m"][n][i], k) for n in names if n != "kalman")]
        rows.append("| " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    root = Path(argv[0] if argv else "docs/results")
    sections = [("example1", "Example 1"), ("example2", "Example 2"), ("example3", "Example 3"),
                ("example4", "Example 4, case 1"), ("example4-case2", "Example 4, case 2"),
                ("example5", "Example 5, case 1"), ("example5-case2", "Example 5, case 2"),
                ("abl-delta", "Ablation: delta reading heading-relative"),
                ("abl-box0", "Ablation: no prediction box"),
                ("abl-box1", "Ablation: box half-width 1 m"),
                ("abl-box5", "Ablation: box half-width 5 m"),
                ("abl-psd", "Ablation: joint PSD relaxation"),
                ("abl-iter4", "Ablation: WMMA with 4 iterations"),
                ("abl-rawfix", "Ablation: Kalman without smoothing (raw TDOA fix)"),
                ("abl-nomultipath", "Ablation: multipath off (60 dB)")]
    for tag, title in sections:
        p = root / f"{tag}.json"
        if p.exists():
            print(simulate_table(p, title))
            print()
    if (root / "fig5.json").exists():
        print(sweep_table(root / "fig5.json"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
