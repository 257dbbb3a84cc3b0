"""PNG figures in the style of the paper's: trajectories (Fig. 3), RMSE over epochs with
the PCRB (Fig. 4), RMSE against the multipath level (Fig. 5)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .scenario import Scenario  # noqa: E402

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from .scoring import RunScore


def _color(name: str) -> str:
    """The estimator's colour from its registry entry."""
    from .estimators import get

    try:
        return get(name).color
    except ValueError:
        return "tab:purple"


def plot_trajectories(ax: Axes, sc: Scenario, traces: dict) -> None:
    """Fig. 3: anchors, the true target path, each estimator's estimate and mobile paths
    (first Monte Carlo run)."""
    a = sc.anchors
    ax.scatter(a[:, 0], a[:, 1], marker="^", c="k", s=40, label="anchors", zorder=3)
    first = next(iter(traces.values()))[0]
    y = first.truth_target
    ax.plot(y[:, 0], y[:, 1], "k-", lw=2, label="target (truth)")
    for name, runs in traces.items():
        t = runs[0]
        e = t.est_target
        ax.plot(e[:, 0], e[:, 1], ".", ms=3, color=_color(name), label=f"{name} estimate")
        for z in t.truth_mobiles.values():
            ax.plot(z[:, 0], z[:, 1], "--", lw=1.2, color=_color(name))
            ax.plot(z[0, 0], z[0, 1], "s", color=_color(name), ms=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{sc.name}: trajectories (run 0; dashed = mobile sensors)")
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)


def plot_rmse_over_epochs(ax: Axes, summaries: dict, pcrb: np.ndarray | None, runs: int) -> None:
    """Fig. 4: target RMSE per epoch over the Monte Carlo runs, and the PCRB."""
    for name, block in summaries.items():
        r = np.array([np.nan if x is None else x for x in block["target_rmse_by_epoch_m"]])
        ax.semilogy(np.arange(len(r)), r, color=_color(name), label=name)
    if pcrb is not None and np.all(np.isfinite(pcrb)):
        ax.semilogy(np.arange(len(pcrb)), pcrb, "k:", lw=2, label="PCRB")
    ax.set_xlabel("epoch")
    ax.set_ylabel("target RMSE (m)")
    ax.set_title(f"target RMSE over {runs} runs")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")


def simulate_figure(path: Path, sc: Scenario, traces: dict, summaries: dict,
                    pcrb: np.ndarray | None, runs: int) -> None:
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(14, 6))
    plot_trajectories(ax1, sc, traces)
    plot_rmse_over_epochs(ax2, summaries, pcrb, runs)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def sweep_figure(path: Path, param: str, values: list, results: dict, pcrb: list | None,
                 title: str) -> None:
    """Fig. 5: average target RMSE against the swept parameter."""
    fig, ax = plt.subplots(figsize=(7, 5))
    for name, rmses in results.items():
        r = [np.nan if x is None else x for x in rmses]
        ax.semilogy(values, r, "o-", color=_color(name), label=name)
    if pcrb is not None and all(p is not None for p in pcrb):
        ax.semilogy(values, pcrb, "k:", lw=2, label="PCRB (anchors)")
    ax.set_xlabel(param)
    ax.set_ylabel("average target RMSE (m)")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


RUN_FIGURE_SIZE = (12.0, 8.0)  # inches; at RUN_FIGURE_DPI: 1200 x 800 pixels
RUN_FIGURE_DPI = 100


def run_figure(path: Path, score: RunScore, anchors: dict, capture_radius: float | None = None,
               title: str = "") -> None:
    """summary.png of one run (a scoring.RunScore): the map (anchors, true and estimated
    paths), the position error with the tracker's 2-sigma radius where it has a covariance
    (and the SDP fix's error), the true range of each mobile to the target, and the fusion
    latency (or the solve time, offline)."""
    from .recording.layout import COVARIANCE_SIGMAS, emitter_colors

    def rgb(c: Sequence[float]) -> tuple[float, ...]:
        return tuple(v / 255 for v in c)

    fig, axes = plt.subplots(2, 2, figsize=RUN_FIGURE_SIZE)
    (ax_map, ax_err), (ax_range, ax_lat) = axes
    epochs = np.arange(score.epochs)
    y, e = score.target_truth, score.target_est
    c_truth, c_est = emitter_colors("target/0")

    if anchors:
        a = np.array([np.asarray(p, dtype=float)[:2] for p in anchors.values()])
        ax_map.scatter(a[:, 0], a[:, 1], marker="^", c="k", s=40, label="anchors", zorder=3)
    ax_map.plot(y[:, 0], y[:, 1], "-", lw=2, color=rgb(c_truth), label="target (truth)")
    ax_map.plot(e[:, 0], e[:, 1], ".", ms=3, color=rgb(c_est), label="target estimate")
    for i, k in enumerate(score.mobiles):
        mt, me = emitter_colors(k)
        z, ze = score.mobile_truth[:, i], score.mobile_est[:, i]
        ax_map.plot(z[:, 0], z[:, 1], "--", lw=1.2, color=rgb(mt), label=f"{k} (truth)")
        ax_map.plot(ze[:, 0], ze[:, 1], ".", ms=2, color=rgb(me), label=f"{k} estimate")
        ok = np.flatnonzero(np.isfinite(z[:, 0]))
        if ok.size:
            ax_map.plot(z[ok[0], 0], z[ok[0], 1], "s", color=rgb(mt), ms=5)
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_xlabel("x (m)")
    ax_map.set_ylabel("y (m)")
    ax_map.set_title("map (dashed = mobile sensors)")
    ax_map.legend(fontsize=7, loc="best")

    err = np.sqrt(score.target_sq)
    band = COVARIANCE_SIGMAS * score.target_sigma
    if np.isfinite(band).any():
        ax_err.fill_between(epochs, 0, band, color=rgb(c_est), alpha=0.15, lw=0,
                            label=f"{COVARIANCE_SIGMAS:g}-sigma (tracker covariance)")
    ax_err.plot(epochs, err, "-", color=rgb(c_est), lw=1.5, label="target error")
    sdp = np.sqrt(score.sdp_target_sq)
    if np.isfinite(sdp).any():
        ax_err.plot(epochs, sdp, ":", color="tab:orange", lw=1.2, label="target error (SDP fix)")
    for i, k in enumerate(score.mobiles):
        _, me = emitter_colors(k)
        ax_err.plot(epochs, np.sqrt(score.mobile_sq[:, i]), "-", color=rgb(me), lw=1,
                    label=f"{k} error")
    ax_err.set_xlabel("epoch")
    ax_err.set_ylabel("position error (m)")
    ax_err.set_title("position error")
    ax_err.legend(fontsize=7, loc="best")

    for i, k in enumerate(score.mobiles):
        mt, _ = emitter_colors(k)
        ax_range.plot(epochs, score.ranges[:, i], "-", color=rgb(mt), label=f"{k} (true)")
    if capture_radius:
        ax_range.axhline(capture_radius, color=rgb(c_truth), ls="--", lw=1,
                         label="capture radius")
    ax_range.set_xlabel("epoch")
    ax_range.set_ylabel("range to the target (m)")
    ax_range.set_title("range to the target")
    if score.mobiles or capture_radius:
        ax_range.legend(fontsize=7, loc="best")

    lat = 1e3 * score.latency_s
    if np.isfinite(lat).any():
        ax_lat.plot(epochs, lat, ".", ms=3, color="tab:purple", label="fusion latency")
        ax_lat.set_ylabel("fusion latency (ms)")
        ax_lat.set_title("fusion latency (first TOA -> estimate published)")
    else:
        ax_lat.plot(epochs, 1e3 * score.solve_s, ".", ms=3, color="tab:cyan",
                    label="solve time")
        ax_lat.set_ylabel("solve time (ms)")
        ax_lat.set_title("solve time (offline: no fusion latency)")
    ax_lat.set_xlabel("epoch")
    ax_lat.legend(fontsize=7, loc="best")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=RUN_FIGURE_DPI)
    plt.close(fig)
