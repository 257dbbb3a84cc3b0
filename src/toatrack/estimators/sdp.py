"""Min-max SDP trackers of Sections 4-5: MMA (20)/(22), joint MMA (24), WMMA (27)-(28).

Variants (`SdpTracker(setup, variant=...)`):

* ``mma``: eq. (20) for the target and eq. (22) for every mobile sensor, each on its own
  (the mobile's TOA of the target, phi, is not used); unit weights.
* ``mma-joint``: eq. (24), one problem over the target and all M mobile sensors, with one phi
  row per mobile and a single eps bounding every row; unit weights.
* ``wmma``: the weighted joint problem (27) with the weights (28), iterated
  (`settings.iterations` solves: unit weights first, then (28) at the previous iterate).
* ``wmma-separate``: the weights (28), iterated, on the separate problems (20) and (22).

Every setting is a field of `SdpSettings`. The problems are described once, backend-neutral
(`sdp_problem.Problem`), and solved by `sdp_clarabel` (default: written directly for
clarabel.DefaultSolver) or `sdp_cvxpy` (the same problems through cvxpy; the cross-check,
imported only when chosen).

Formulation (all choices explicit):

* Distance domain. Each emitter's TOAs get a reference time subtracted first (the smallest
  TOA of that emitter's samples; the target's reference also serves its phi rows since they
  share t_0), then r = c (toa - ref). So the solver sees metres even at epoch 1e5 with
  c = 3e8 m/s; t_0 becomes c (t_emit - ref), a nuisance that is never output.
* Coordinates are centred on the centroid o of this epoch's anchor rows and divided by their
  RMS radius s: rows are O(1) for any field size or offset. The min-max argmin and the
  relaxation (16)+(19) are invariant under this change; the "paper" phi bound (23) is not
  translation invariant (it relaxes |y + z|^2 >= 0, an origin-dependent fact), so fixing the
  origin to the anchor centroid is what makes the estimate move with the scene.
* Residual rows (14): Lambda_i = t_s - 2 r_i t_0 + r_i^2 - (y_s - 2 x_i^T y + |x_i|^2), i.e.
  A @ v + b with v = [y, y_s, t_0, t_s], weights folded in, built with numpy for all rows at
  once; |Lambda_i| <= eps is two linear rows.
* LMIs (16) are written as the equivalent second-order cones |y|^2 <= y_s, t_0^2 <= t_s
  (Schur complement of [[I, y], [y^T, y_s]] >= 0; cheaper in Clarabel than PSD cones).
* Box (17)/(21) around the prediction, as the RLT rows (19) with a, b (resp. d, e, the typos
  of (22)/(24) corrected), plus the plain linear box a <= y <= b (`linear_box`, default on:
  the RLT rows only bound the *sum* over axes of (y_l - a_l)(b_l - y_l)). A disabled box
  (first epoch, half-width 0) has its rows read "1 >= 0", so the problem keeps its shape
  ("0 >= 0" rows would break strict feasibility, which interior-point methods dislike).
* Trust bounds y_s <= rho^2, t_s <= rho^2 (scaled units, rho = `trust_radius` network radii):
  without an active box the relaxation leaves y_s and t_s free to grow together (only their
  difference enters (14)), i.e. an unbounded optimal face; the bounds make it compact and are
  inactive for emitters within rho network radii of the anchor centroid.
* Joint relaxation "paper": q_k stands for y^T z_k with |q_k| <= (y_s + z_s,k)/2 (23);
  "psd": one PSD block [[I, y, z_1..], [y^T, y_s, q..], [z^T, q, z_s]] >= 0 (tighter, and
  translation invariant).
* Missing receivers: an emitter's rows are padded to a multiple of 8 row slots, the absent
  ones masked (|0| <= eps), so a few missing anchors reuse the same solver. The padding is a
  function of the epoch's own row count (a capacity grown over past epochs would make the
  answer depend on history). Joint problems hold the target and the mobiles with at least
  `min_anchors` rows; without a usable target the mobiles are solved separately.
* Large N (`generation_rows`): an emitter heard by more anchors is solved by exact
  constraint generation (the rows with the largest residual at a guess first, then the
  violated ones until none is), which returns the full problem's optimal value.
* One eps for all rows (24) leaves the block that does not attain eps free inside its
  eps-sublevel set (the solver returns some interior point of that face, so the estimate
  is not unique and not exactly rotation-equivariant). `tiebreak` > 0 (default 0 = the
  paper) adds per-block eps_e <= eps and minimises eps + tiebreak * sum(eps_e), which picks
  each block's own min-max point inside that set. It did not improve accuracy on Example 1.
* Determinism: every epoch is a pure function of its inputs (a reused estimator equals a
  fresh one after `reset()`; the distributed fusion equals the offline simulator). The
  Clarabel backend keeps one solver per problem shape and updates its data in place with
  equilibration off: the measured fastest exact option (a solver updated in place with
  equilibration on keeps the scaling of the first problem it saw and moved positions by
  2-4 cm; off, its answers are bitwise those of a fresh solver, tested). The cvxpy backend
  builds a fresh Clarabel solver per solve (`warm_start=False`) for the same reason.
* Mobile sensors move as commanded: each one's track is dead-reckoned from its command,
  capped at its top speed (`setup.mobile_max_speeds`), and corrected by each SDP fix with
  the gain `mobile_fix_gain` (bounds a real vehicle's drift); its box (21) is centred on
  that prediction, or on a filter's after `set_track`. (Centring it on the mobile's own last
  SDP fix, as before, made the estimate random-walk.) Estimate.mobiles is the track; the
  raw SDP fixes are in Estimate.sdp_mobiles (and the target's in sdp_position).
* A solve whose status is not "optimal" (or that raises) falls back to the prediction
  (status "predicted", reason in `detail`); in the joint variants the emitters are then
  re-solved separately first, so one bad block does not take the others down.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, overload

import numpy as np

from ..model import (
    EpochData,
    Estimate,
)
from .base import Estimator, TrackerSetup, TrackState, array, epoch_status, vec
from .epoch import EpochPreparer, PreparedEpoch
from .registry import EstimatorInfo
from .sdp_problem import Block, Problem, Solution
from .sdp_settings import SdpSettings, sdp_settings

if TYPE_CHECKING:
    from .sdp_clarabel import ClarabelBackend
    from .sdp_cvxpy import CvxpyBackend

__all__ = ["VARIANTS", "ESTIMATORS", "SdpSettings", "SdpTracker", "make_backend", "sdp_settings"]

VARIANTS = ("mma", "mma-joint", "wmma", "wmma-separate")


@dataclass(frozen=True)
class _Frame:
    """The epoch's scaled coordinates: centred on the centroid of its anchor rows and
    divided by their RMS radius (module docstring)."""

    origin: np.ndarray
    scale: float

    @classmethod
    def of(cls, prep: PreparedEpoch, dimension: int) -> _Frame:
        present = [prep.rows[e].positions for e in prep.rows if len(prep.rows[e])]
        if not present:
            return cls(np.zeros(dimension), 1.0)
        P = np.concatenate(present) if len(present) > 1 else present[0]
        o = P.sum(axis=0) / len(P)
        d = P - o
        s_len = math.sqrt(float(np.vdot(d, d)) / len(P))
        if not s_len > 1e-9:
            s_len = 1.0
        return cls(o, s_len)


def _target_reference(prep: PreparedEpoch, target: str) -> float | None:
    """The target's reference time: its smallest TOA, or a smaller phi (they share t_0)."""
    ref_t = float(prep.rows[target].toa.min()) if len(prep.rows[target]) else None
    if prep.phi:
        ph = min(prep.phi.values())
        ref_t = ph if ref_t is None else min(ref_t, ph)
    return ref_t


@dataclass
class _Tally:
    """What an epoch's solves found and cost."""

    est: dict[str, np.ndarray] = field(default_factory=dict)  # scaled estimates
    failed: dict[str, str] = field(default_factory=dict)  # emitter -> why
    solver_s: float = 0.0
    n_solves: int = 0
    n_calls: int = 0
    n_phi_used: int = 0
    fallback: bool = False  # the joint solve failed: emitters re-solved separately

    def count(self, sol: Solution) -> None:
        self.solver_s += sol.solver_s
        self.n_calls += sol.n_solver_calls
        self.n_solves += 1


class SdpTracker(Estimator):
    """Min-max SDP tracker; see the module docstring for the variants and choices.

    Every setting comes from `setup.settings` (an SdpSettings, or an object with its field
    names); keyword arguments override single settings (tests). `capacity` (cvxpy backend
    only): the anchor rows per emitter its first programs are compiled for.
    """

    def __init__(self, setup: TrackerSetup, variant: str = "wmma", *,
                 capacity: int | None = None, **overrides: Any) -> None:
        super().__init__(setup)
        if variant not in VARIANTS:
            raise ValueError(f"unknown SDP variant {variant!r}; choose from {', '.join(VARIANTS)}")
        self.settings = sdp_settings(setup.settings, **overrides)
        self.name = variant
        self.variant = variant
        self.joint = variant in ("mma-joint", "wmma")
        self.weighted = variant in ("wmma", "wmma-separate")
        self._prep = EpochPreparer.for_setup(setup)
        self.backend = make_backend(self.settings, capacity or 0)
        self.reset()

    # ------------------------------------------------------------------ state

    def reset(self, seed: int | None = None) -> None:
        """Forget the track (built problems are kept: they hold no state)."""
        self._y: np.ndarray | None = None
        self._v = np.zeros(self.setup.dimension)
        self._z = {k: np.asarray(self.setup.mobile_starts[k], float).copy()
                   for k in self.setup.mobile_ids}
        self._prep.reset()

    def set_track(self, position: np.ndarray | None, velocity: np.ndarray | None,
                  mobiles: dict[str, np.ndarray] | None = None) -> None:
        """Replace the track this tracker predicts from (its last target position and
        velocity, each mobile's track). A filter that runs this SDP as its prior-free anchor
        calls it after each epoch, so the next epoch's boxes are centred on the filter's
        prediction (+ dT v, + dT u), not on the SDP's own noisier fixes. None leaves a part
        as is."""
        if position is not None:
            self._y = np.asarray(position, float).copy()
        if velocity is not None:
            self._v = np.asarray(velocity, float).copy()
        for k, z in (mobiles or {}).items():
            if k in self._z:
                self._z[k] = np.asarray(z, float).copy()

    def export_state(self) -> TrackState:
        """The track (exact: the built problems hold no state)."""
        last = self._prep.last_epoch
        return TrackState(epoch=-1 if last is None else last, target=self.setup.target,
                          estimator=self.name,
                          position=None if self._y is None else vec(self._y),
                          velocity=vec(self._v),
                          mobiles={k: vec(z) for k, z in self._z.items()})

    def resume(self, state: TrackState) -> None:
        """Go on from `state` (any estimator's: only its generic part is read)."""
        m = self.setup.dimension
        y = None if state.position is None else array(state.position, (m,))
        v = np.zeros(m) if state.velocity is None or y is None else array(state.velocity, (m,))
        z = {k: array(p, (m,)) for k, p in state.mobiles.items() if k in self._z}
        self._y, self._v = y, v
        self._z.update(z)
        self._prep.resume(state.epoch)

    @property
    def n_compiled(self) -> int:
        """Problem shapes built so far (cvxpy: compiled programs; dropping receivers must
        not add any)."""
        return self.backend.n_shapes

    # ------------------------------------------------------------------ step

    def step(self, data: EpochData, controls: dict[str, np.ndarray],
             expected: Iterable[str] | None = None) -> Estimate:
        t_start = time.perf_counter()
        st = self.setup
        prep = self._prep.prepare(data, expected)
        notes = prep.notes(st.min_anchors)
        dT = prep.dt if prep.dt is not None else st.epoch_interval
        y_pred, z_pred = self._predict(prep, dT, controls)
        frame = _Frame.of(prep, st.dimension)
        ref_t = _target_reference(prep, st.target)
        blocks = self._blocks(prep, frame, ref_t, y_pred, z_pred)
        tally = _Tally()
        if self.joint and st.target in blocks:
            assert ref_t is not None  # the target's block was built relative to it
            self._solve_joint(blocks, prep, frame, ref_t, tally, notes)
        if not self.joint or tally.fallback:
            self._solve_separate(blocks, frame, tally)
        for e, why in tally.failed.items():
            notes.append(f"{e}: {why}, predicted")
        mob_out, mob_fix, mobile_predicted = self._update_mobiles(tally.est, frame, z_pred)
        y, target_predicted = self._update_target(tally.est, frame, y_pred, dT, notes)

        missing = prep.missing
        status = epoch_status(target_predicted,
                              bool(missing or mobile_predicted or tally.failed or prep.rejected
                                   or tally.fallback))
        n_toa = sum(len(prep.rows[e]) for e in tally.est) + tally.n_phi_used
        elapsed = time.perf_counter() - t_start
        return Estimate(epoch=data.epoch, position=y, velocity=self._v.copy(), mobiles=mob_out,
                        estimator=self.name, status=status, iterations=tally.n_solves,
                        n_toa=n_toa, missing=list(missing), solve_s=elapsed,
                        solver_s=tally.solver_s, target=st.target,
                        detail="; ".join(notes), rejected=dict(prep.rejected),
                        sdp_position=None if target_predicted else y.copy(),
                        sdp_mobiles=mob_fix,
                        timings={"sdp": elapsed, "clarabel_calls": float(tally.n_calls)})

    def _predict(self, prep: PreparedEpoch, dT: float, controls: Mapping[str, np.ndarray]
                 ) -> tuple[np.ndarray | None, dict[str, np.ndarray]]:
        """The predictions (17)/(21): the target's from its velocity, each mobile's from
        its command (none on the first epoch: no interval over which one was executed)."""
        mids = self.setup.mobile_ids
        y_pred = None if self._y is None else self._y + dT * self._v
        if prep.dt is None:
            z_pred = {k: self._z[k].copy() for k in mids}
        else:
            z_pred = {k: self._z[k] + dT * self._command(k, controls) for k in mids}
        return y_pred, z_pred

    def _blocks(self, prep: PreparedEpoch, frame: _Frame, ref_t: float | None,
                y_pred: np.ndarray | None, z_pred: dict[str, np.ndarray]) -> dict[str, Block]:
        """Each usable emitter's rows in scaled distance units, with its box (17)/(21)."""
        S = self.settings
        tgt = self.setup.target
        o, s_len = frame.origin, frame.scale
        c = self.setup.signal_speed
        blocks: dict[str, Block] = {}
        for e, er in prep.rows.items():
            if not prep.usable[e]:
                continue
            ref = ref_t if e == tgt else float(er.toa.min())
            if e == tgt:
                h = S.box_halfwidth
                box = None if (y_pred is None or h <= 0) else ((y_pred - o) / s_len, h / s_len)
            else:
                h = S.mobile_box_halfwidth
                box = None if h <= 0 else ((z_pred[e] - o) / s_len, h / s_len)
            r = (c / s_len) * (er.toa - ref)
            blocks[e] = Block(X=(er.positions - o) / s_len, r=r, w=np.ones(len(r)), box=box)
        return blocks

    def _iterations(self) -> int:
        return self.settings.iterations if self.weighted else 1

    def _solve_joint(self, blocks: dict[str, Block], prep: PreparedEpoch, frame: _Frame,
                     ref_t: float, tally: _Tally, notes: list[str]) -> None:
        """The joint problem (24)/(27) over the target and the usable mobiles, iterated
        with the weights (28); a failed solve sets `tally.fallback` (the caller then
        solves the emitters separately)."""
        c = self.setup.signal_speed
        s_len = frame.scale
        floor = self.settings.weight_floor / s_len
        order = [self.setup.target] + [k for k in self.setup.mobile_ids if k in blocks]
        phi_ok = np.array([k in prep.phi for k in order[1:]], bool)
        phi_r = np.array([(c / s_len) * (prep.phi[k] - ref_t) if k in prep.phi else 0.0
                          for k in order[1:]])
        phi_w = phi_ok.astype(float)
        blks = [blocks[e] for e in order]
        hint: list[np.ndarray] | None = None  # the previous iterate (lifted, positions)
        prev: list[np.ndarray] | None = None
        for it in range(self._iterations()):
            if it > 0:
                assert prev is not None
                phi_w = _reweight(blks, prev, floor, phi_ok)
            sol = self.backend.solve(self._problem(blks, True, phi_r, phi_w), hint)
            tally.count(sol)
            if not sol.ok:
                notes.append(f"joint solve {it + 1}: {sol.status}; "
                             "emitters re-solved separately")
                tally.fallback = True
                return
            hint, prev = sol.lifted, sol.positions
        tally.est = dict(zip(order, sol.positions, strict=True))
        tally.n_phi_used = int(phi_ok.sum())

    def _solve_separate(self, blocks: dict[str, Block], frame: _Frame, tally: _Tally) -> None:
        """Each emitter on its own (20)/(22), iterated with the weights (28); a failed
        solve leaves that emitter out of `tally.est` (it is predicted)."""
        floor = self.settings.weight_floor / frame.scale
        for e, blk in blocks.items():
            blk.w = np.ones(len(blk.r))
            hint: list[np.ndarray] | None = None
            prev: list[np.ndarray] | None = None
            for it in range(self._iterations()):
                if it > 0:
                    assert prev is not None
                    _reweight([blk], prev, floor)
                sol = self.backend.solve(self._problem([blk], False), hint)
                tally.count(sol)
                if not sol.ok:
                    tally.failed[e] = f"solve {it + 1}: {sol.status}"
                    break
                hint, prev = sol.lifted, sol.positions
            else:
                assert prev is not None  # iters >= 1 solves, none failed
                tally.est[e] = prev[0]

    def _update_mobiles(self, est: dict[str, np.ndarray], frame: _Frame,
                        z_pred: dict[str, np.ndarray]
                        ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], bool]:
        """Each mobile's track: its prediction corrected by its SDP fix with the gain
        `mobile_fix_gain`, or the prediction alone. Returns (tracks, fixes, any predicted)."""
        mob_out: dict[str, np.ndarray] = {}
        mob_fix: dict[str, np.ndarray] = {}
        mobile_predicted = False
        g = self.settings.mobile_fix_gain
        for k in self.setup.mobile_ids:
            if k in est:
                fix = frame.origin + frame.scale * est[k]
                mob_fix[k] = fix
                self._z[k] = z_pred[k] + g * (fix - z_pred[k])
                mob_out[k] = self._z[k].copy()
            else:
                self._z[k] = z_pred[k]
                mob_out[k] = z_pred[k].copy()
                mobile_predicted = True
        return mob_out, mob_fix, mobile_predicted

    def _update_target(self, est: dict[str, np.ndarray], frame: _Frame,
                       y_pred: np.ndarray | None, dT: float, notes: list[str]
                       ) -> tuple[np.ndarray, bool]:
        """The target's output (its fix, else its prediction, else the anchor centroid)
        and its smoothed velocity. Returns (position, predicted)."""
        tgt = self.setup.target
        target_predicted = tgt not in est
        if not target_predicted:
            y = frame.origin + frame.scale * est[tgt]
        elif y_pred is not None:
            y = y_pred.copy()
        else:
            y = frame.origin.copy()
            notes.append("target: no prior yet, reporting the anchor centroid")
        sm = self.settings.velocity_smoothing
        if self._y is not None:
            self._v = sm * (y - self._y) / dT + (1.0 - sm) * self._v
        if not (target_predicted and self._y is None):
            self._y = y.copy()
        return y, target_predicted

    def _command(self, k: str, controls: Mapping[str, np.ndarray] | None) -> np.ndarray:
        """The velocity mobile k executed over the last epoch: its command (held by the
        caller when no new one came), capped at its top speed as the vehicle does."""
        u = controls.get(k) if controls else None
        if u is None:
            return np.zeros(self.setup.dimension)
        u = np.asarray(u, float)
        vmax = self.setup.mobile_max_speeds.get(k, 0.0)
        if vmax > 0:
            speed = float(np.sqrt(u @ u))
            if speed > vmax:
                u = u * (vmax / speed)
        return u

    def _problem(self, blks: list[Block], joint: bool, phi_r: np.ndarray | None = None,
                 phi_w: np.ndarray | None = None) -> Problem:
        S = self.settings
        return Problem(dim=self.setup.dimension, blocks=blks, joint=joint, phi_r=phi_r,
                       phi_w=phi_w, relaxation=S.joint_relaxation if joint else "paper",
                       linear_box=S.linear_box, trust=S.trust_radius,
                       tiebreak=S.tiebreak if joint else 0.0)


def make_backend(settings: SdpSettings, capacity: int = 0) -> ClarabelBackend | CvxpyBackend:
    """The solver backend the settings name (cvxpy imported only here, only if chosen)."""
    if settings.backend == "cvxpy":
        from .sdp_cvxpy import CvxpyBackend

        return CvxpyBackend(capacity=capacity)
    from .sdp_clarabel import ClarabelBackend

    return ClarabelBackend(generation_rows=settings.generation_rows)


@overload
def _reweight(blks: list[Block], positions: list[np.ndarray], floor: float,
              phi_ok: np.ndarray) -> np.ndarray: ...
@overload
def _reweight(blks: list[Block], positions: list[np.ndarray], floor: float,
              phi_ok: None = None) -> None: ...
def _reweight(blks: list[Block], positions: list[np.ndarray], floor: float,
              phi_ok: np.ndarray | None = None) -> np.ndarray | None:
    """Weights (28) at the previous iterate, distances clamped below at the floor, then
    scaled so the largest weight is 1 (the min-max argmin is scale-free; the conditioning
    is not). Joint (phi_ok given; block 0 the target): one scale for all rows, phi rows
    included, and the phi weights are returned; separate: one block at a time."""
    f2 = floor * floor
    raw = []
    for blk, p in zip(blks, positions, strict=True):
        d = blk.X - p
        raw.append(1.0 / np.maximum(np.einsum("ij,ij->i", d, d), f2))
    wmax = max(float(w.max()) for w in raw)
    phi_w = None
    if phi_ok is not None:
        y = positions[0]
        phi_w = np.zeros(len(phi_ok))
        for i, (z, ok) in enumerate(zip(positions[1:], phi_ok.tolist(), strict=True)):
            if ok:
                d = y - z
                phi_w[i] = 1.0 / max(float(d @ d), f2)
        if len(phi_w):
            wmax = max(wmax, float(phi_w.max()))
    inv = 1.0 / wmax if wmax > 0 else 1.0
    for blk, w in zip(blks, raw, strict=True):
        blk.w = w * inv
    return None if phi_w is None else phi_w * inv


# ------------------------------------------------------------------ registry

_LEGACY = {k: k for k in ("box_halfwidth", "mobile_box_halfwidth", "iterations", "weight_floor",
                          "velocity_smoothing", "joint_relaxation", "linear_box", "trust_radius",
                          "tiebreak")}


def _factory(variant: str) -> Callable[[TrackerSetup], SdpTracker]:
    def make(setup: TrackerSetup) -> SdpTracker:
        return SdpTracker(setup, variant=variant)
    return make


ESTIMATORS = [
    EstimatorInfo(name="mma", summary="eq. (20) for the target and (22) for each mobile, "
                  "separately, unweighted", factory=_factory("mma"), table="sdp",
                  settings=SdpSettings, color="tab:blue", rank=30, legacy_keys=_LEGACY,
                  noise_free_tolerance_m=1e-4),
    EstimatorInfo(name="mma-joint", summary="the joint problem (24) over target and all "
                  "mobiles, with the phi rows", factory=_factory("mma-joint"), table="sdp",
                  settings=SdpSettings, uses_phi=True, color="tab:green", rank=31,
                  noise_free_tolerance_m=1e-4),
    EstimatorInfo(name="wmma", summary="the weighted joint problem (27) with weights (28), "
                  "iterated (2 solves per epoch)", factory=_factory("wmma"), table="sdp",
                  settings=SdpSettings, uses_phi=True, color="tab:red", rank=10,
                  noise_free_tolerance_m=1e-4),
    EstimatorInfo(name="wmma-separate", summary="the weights (28) on the separate problems",
                  factory=_factory("wmma-separate"), table="sdp", settings=SdpSettings,
                  color="tab:orange", rank=32, noise_free_tolerance_m=1e-4),
]
