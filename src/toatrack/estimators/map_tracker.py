"""`map`: an iterated Laplace (MAP) filter with the scenario's exact TOA likelihood,
anchored by the joint WMMA SDP (the default estimator).

State: the target [y, v] (constant velocity) and every mobile sensor's position z_k (it
moves as commanded: z' = z + dT cap(u), a small random walk around it). Each epoch:

1. **Predict** the Gaussian prior N(x_pred, P_pred) (CV model for the target with the
   process noise of the table; "kalman": the tuned value the PCRB uses, times
   `process_noise_scale`).
2. **SDP anchor**: the joint WMMA SDP (sdp.py, in process) solves the epoch with its boxes
   centred on this filter's prediction (`set_track`); its raw fixes go out as
   Estimate.sdp_position / sdp_mobiles. It starts a track (no prior: the first epoch's SDP
   has no box) and re-starts a lost one (below).
3. **Prediction gate**: every row's residual at the prediction (the emitter's offset b by a
   median) is turned into a normal score under the likelihood with the prediction's
   variance along the row added; |score| > `glitch_gate` is rejected ("glitch" if early,
   "outlier" if late). Links the detector (6) flagged are left out ("nlos" / "bias").
4. **MAP**: minimise  0.5 |x - x_pred|^2_{P_pred^-1} + sum_i nll(r_i - b_e - d_i(x); d_i)
   + the emission-time priors of the offsets, over the state and one offset b per emitter,
   by Gauss-Newton (exact gradient of the exact log-likelihood, its log-concave curvature
   as the Hessian, backtracking line search), warm-started from the prediction. The phi rows
   (a mobile's TOA of the target, offset b_target) couple y and z_k. Rows whose normal score
   at the optimum exceeds `outlier_gate` are dropped one at a time and the fit resumed
   ("outlier"). The Hessian at the optimum is the posterior information; its inverse's
   state block (the offsets marginalised) is the posterior covariance.
   **Adaptive process noise**: after the first fit, the target's normalised innovation q
   (data-only fix against the prediction, chi-square with m dof) above its
   `maneuver_quantile` quantile scales the prediction's target block by q / m and the MAP
   is refitted, so a turn the CV model missed is followed rather than fitted as outliers
   (without it the 3-D NLOS room's track overshot every corner by 0.5-1 m at a 0.03 m
   posterior std, and the link detector then flagged the clean links).
5. **Lost track**: when more than `lost_fraction` of an emitter's rows fail a gate (the
   prediction gate or the posterior gate), or its normalised innovation (the data-only
   fix, one Newton step from the MAP, against the prediction) exceeds `innovation_gate`,
   the SDP is re-solved without the target box (a prior-free fix) and the MAP is re-run
   with a diffuse prior from it and from the target's own TDOA fix (the relaxation can
   land in a mirror basin of a nearly planar anchor field); the better re-started track
   is kept if it explains the rows better (truncated squared normal scores lower by
   `restart_margin`), so a jump of the target or a wrong prior is
   recovered at once while a few NLOS links never reset a good track.
6. **Link detector**: an exponential average (weight `bias_memory`) of each link's normal
   score at the posterior; a link whose average exceeds `bias_on` (one-sided: a persistent
   extra range) is left out of the fit until it falls below `bias_off`, so a persistent
   bias is not averaged into the position. At least min_anchors + 1 rows per emitter stay,
   and at most `max_flagged_share` of them are left out.

Every rejected TOA is counted by reason in Estimate.rejected (with the epoch preparation's
own reasons). Estimate.timings holds {"sdp": s, "filter": s}. Deterministic: a pure
function of the inputs and reset().

Code: the package `toatrack.estimators.map` (settings.py the table, state.py the state and
motion model, rows.py the measurement rows, solver.py the MAP fit, policies.py the gates,
tests and detectors as small typed objects, tracker.py the epoch loop). This module keeps
the names importable and holds the registry entry.
"""

from __future__ import annotations

from typing import Any

from .map import MapSettings, MapTracker
from .registry import EstimatorInfo
from .sdp import SdpSettings

__all__ = ["ESTIMATORS", "MapSettings", "MapTracker"]


# ------------------------------------------------------------------ registry


def _resolve(scenario: Any) -> dict:
    """Scenario hook: the Kalman baseline's tuned process noise if "kalman", and the
    scenario's [estimator.sdp] copied into [estimator.map.sdp] unless that is given."""
    from .kalman import resolve_process_noise

    out: dict = {}
    mine = scenario.estimator.map
    if mine.process_noise == "kalman":
        out["process_noise"] = resolve_process_noise(scenario) * mine.process_noise_scale
    raw_map = (scenario.raw.get("estimator") or {}).get("map") or {}
    if "sdp" not in raw_map:
        base = scenario.estimator.sdp
        default = SdpSettings()
        for f in SdpSettings.__struct_fields__:
            v = getattr(base, f)
            if v != getattr(default, f):
                out[f"sdp.{f}"] = _TomlLiteral(v)
    return out


class _TomlLiteral:
    """A value whose repr is its TOML literal (the registry writes hook values as
    `key=repr(value)` overrides; Python's True is not TOML)."""

    def __init__(self, v: object) -> None:
        self.v = v

    def __repr__(self) -> str:
        if isinstance(self.v, bool):
            return "true" if self.v else "false"
        return repr(self.v)


ESTIMATORS = [EstimatorInfo(
    name="map",
    summary="iterated Laplace (MAP) filter with the exact TOA likelihood over target and "
            "mobiles (phi couples them), gated, link-bias detector, started and recovered "
            "by the joint WMMA SDP solved every epoch",
    factory=MapTracker, table="map", settings=MapSettings, uses_phi=True,
    color="tab:cyan", rank=0, resolve=_resolve, noise_free_tolerance_m=1e-3)]
