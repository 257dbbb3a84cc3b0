"""The UWB link model after the UTIL dataset (see `UwbNoise`): its parameters and draws,
its Fisher information for the bound, and each link's slow processes (bias, NLOS
episodes, glitch runs), generated from keyed streams and cached per link."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import msgspec
import numpy as np

from .draws import (
    _BLOCK,
    _EPISODE_CHUNK,
    STREAM_BIAS,
    STREAM_BIAS_DRIFT,
    STREAM_GLITCH,
    STREAM_NLOS,
    STREAM_STALE,
    STREAM_TOA,
    keyed_rng,
)
from .interface import _finite, _meta
from .materials import DEFAULT_MATERIALS, LinkState, Material, ScriptedEvent

_LOS_JITTER = 0.050 / math.sqrt(2.0)  # TDOA jitter 0.050 m, two independent links


class UwbNoise(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """A UWB link: jitter + per-link bias + NLOS episodes + glitches + stale repeats.

    range_error = bias_l(j) + [NLOS episode: extra_e + jitter_e] or [LOS: jitter]
                  + reflection jump (metal episodes) + glitch offset + scripted offsets

    Defaults are per-link numbers derived from issue 11's fit of the UTIL static tests
    (IJRR 2024, see the module docstring), mapped to links as below; on 2026-12-22 they
    were refit from the tests themselves (`scripts/fit_uwb_noise.py DATA --bootstrap 60`,
    docs/noise-models.md "Refit on the static tests") and the values that differed beyond
    their bootstrap uncertainty changed: jitter_dof 7 -> 5.4 (the refit TDOA t has nu =
    7.66, not 10), mixture_tail_weight 0.02 -> 0.036, glitch_max_run 6 -> 2,
    stale_probability 0.30 -> 0.29, and two materials' jitter. The derivation below is
    the first one's, with its numbers. TDOA -> link mapping (tdoa12 = d2 - d1, links independent):
      * jitter: TDOA variance is twice a link's: jitter_std = 0.050 / sqrt(2) = 0.0354 m.
        Excess kurtosis halves in a difference of two iid links, so a link's is twice the
        TDOA's: the TDOA Student-t nu = 10 (excess 6/(nu-4) = 1) becomes nu = 7 per link,
        the TDOA mixture (4 % tail, kurtosis 4.4) a 2 % tail 3x wider per link.
      * bias: does NOT halve. In the UTIL LOS tests anchor 2 and the tag stay fixed and only
        anchor 1 moves, so the across-test spread of the TDOA bias (0.057 m) is the spread
        of one link's bias. (The issue's "~0.040 m per link" divided by sqrt 2, which
        holds only if both links changed between tests.)
      * NLOS extra range, reflections: only the anchor-1 link is blocked, so they map 1:1.
      * glitches: a TDOA glitch comes from one of its two links: the per-link rate is half
        the TDOA rate (3.8e-5 / 2); runs of 1-6 samples (uniform); magnitudes log-normal
        (a CHOICE: smooth, so the Fisher information exists), median sqrt(7 x 378) = 51.4 m
        and log-std 1.0 so that the measured -7 .. -378 m is the 2-sigma range.
      * stale: 30 % of the TDOA records repeat the previous one (the whole record: the
        logger had nothing new). stale_scope = "emission" (default) reproduces that: a
        stale emission makes every receiver repeat, so a TDOA repeats with probability
        0.30; "link" makes each link stale on its own (a TDOA then repeats with p^2).
    Chosen jitter family: Student-t. The TDOA of two iid links is symmetric, so the
    TDOA mixture's offset means cannot be attributed to links; the t needs one shape
    parameter, matches the TDOA kurtosis through the halving rule, and has a closed-form
    Fisher information. ("gaussian-mixture" and "gaussian" stay available; the refit
    script compares all three by log-likelihood on the real TDOA residuals.)
    Temporal structure is not in the static data: NLOS episodes are off by default
    (nlos_start_probability = 0) and every scenario sets its own rate and duration.

    "Stale" for a TOA: the emission time changes every epoch, so repeating the previous
    timestamp would be an error of about c dT, not a stale reading. Here a stale sample
    repeats the previous epoch's range ERROR (jitter, bias, NLOS state, glitch: the whole
    error of the link's last fresh epoch) with the current geometry. That is exactly what
    the static recordings show (an identical value is an identical error) and keeps every
    draw a pure function of its key; a truly stale range would add the lag |d_j - d_k|.
    """

    name: ClassVar[str] = "uwb"

    jitter: Annotated[Literal["student-t", "gaussian-mixture", "gaussian"], _meta(
        "shape of the per-sample jitter (all scaled to std jitter_std)")] = "student-t"
    jitter_std: Annotated[float, _meta(
        "per-link LOS jitter std (m): TDOA 0.050 / sqrt 2", gt=0.0)] = 0.0354
    jitter_dof: Annotated[float, _meta(
        "student-t degrees of freedom per link (static-test refit 5.35 +- 0.38)", gt=2.0)] = 5.4
    mixture_tail_weight: Annotated[float, _meta(
        "gaussian-mixture: weight of the wide component per link", ge=0.0, lt=1.0)] = 0.036
    mixture_tail_ratio: Annotated[float, _meta(
        "gaussian-mixture: wide std / narrow std per link", ge=1.0)] = 3.0
    bias_std: Annotated[float, _meta(
        "std of the per-link bias drawn once per run (m); LOS tests: 0.057", ge=0.0)] = 0.057
    bias_drift_epochs: Annotated[float, _meta(
        "0 = fixed bias; else an AR(1) drift with this correlation time (epochs), "
        "stationary std bias_std", ge=0.0)] = 0.0
    nlos_start_probability: Annotated[float, _meta(
        "per-epoch probability that a LOS link enters an NLOS episode (Markov chain)",
        ge=0.0, le=1.0)] = 0.0
    nlos_mean_epochs: Annotated[float, _meta(
        "mean NLOS episode length (epochs): stop probability 1/nlos_mean_epochs",
        ge=1.0)] = 50.0
    materials: Annotated[tuple[Material, ...], _meta(
        "the NLOS material table; an episode picks one by weight")] = DEFAULT_MATERIALS
    glitch_rate: Annotated[float, _meta(
        "fraction of a link's samples inside glitch runs (TDOA 3.8e-5 / 2)",
        ge=0.0, le=0.5)] = 1.9e-5
    glitch_max_run: Annotated[int, _meta(
        "glitch runs last 1..glitch_max_run epochs, uniformly", ge=1, le=_BLOCK)] = 2
    glitch_median: Annotated[float, _meta(
        "median glitch magnitude (m); the offset is -magnitude", gt=0.0)] = 51.4
    glitch_log_std: Annotated[float, _meta(
        "log-std of the (log-normal) glitch magnitude; 1.0 spans 7-378 m at 2 sigma",
        ge=0.0)] = 1.0
    stale_probability: Annotated[float, _meta(
        "probability that a sample repeats the previous epoch's error", ge=0.0,
        lt=1.0)] = 0.29
    stale_scope: Annotated[Literal["emission", "link"], _meta(
        "emission: all receivers of a stale emission repeat (the dataset's records); "
        "link: each link on its own")] = "emission"
    events: Annotated[tuple[ScriptedEvent, ...], _meta(
        "known offsets on given links and epochs (tests, what-if)")] = ()

    def __post_init__(self) -> None:
        _finite(self)
        if self.nlos_start_probability > 0.0 and not any(m.weight > 0 for m in self.materials):
            raise ValueError("nlos_start_probability > 0 needs a material with weight > 0")
        names = [m.name for m in self.materials]
        if len(set(names)) != len(names):
            raise ValueError(f"materials: duplicate names in {names}")

    # ------------------------------------------------------------------ draws

    def measured_range(self, seed: int, epoch: int, receiver: str, emitter: str,
                       distance: float) -> float:
        return distance + self.range_error(seed, epoch, receiver, emitter, distance)

    def range_error(self, seed: int, epoch: int, receiver: str, emitter: str,
                    distance: float = 0.0) -> float:
        """The range error (m); independent of the distance (constant scale, see fit)."""
        return self.link_state(seed, epoch, receiver, emitter).error

    def link_state(self, seed: int, epoch: int, receiver: str, emitter: str) -> LinkState:
        """Everything the model drew for (seed, epoch, receiver, emitter)."""
        epoch = int(epoch)
        source = epoch
        while source > 0 and self._stale(seed, source, receiver, emitter):
            source -= 1
        _, unit, u_refl, z_refl = _sample_draws(self, seed, source, receiver, emitter)
        link = _link_schedule(self, int(seed), receiver, emitter)
        bias = link.bias(source)
        nlos, material, extra, std = link.episode(source)
        reflection = 0.0
        if nlos and material.reflection_probability > 0.0 and u_refl < \
                material.reflection_probability:
            reflection = material.reflection_mean + material.reflection_std * z_refl
        glitch = link.glitch(source)
        scripted = sum(ev.offset for ev in self.events
                       if ev.receiver == receiver and ev.emitter == emitter
                       and ev.start_epoch <= epoch < ev.start_epoch + ev.epochs)
        error = bias + extra + std * unit + reflection + glitch + scripted
        return LinkState(stale=source != epoch, source_epoch=source, nlos=nlos,
                         material=material.name if nlos else "", extra=extra, bias=bias,
                         glitch=glitch, reflection=reflection, scripted=float(scripted),
                         error=float(error))

    def _stale(self, seed: int, epoch: int, receiver: str, emitter: str) -> bool:
        if self.stale_probability == 0.0:
            return False
        if self.stale_scope == "emission":
            return _emission_stale_u(int(seed), int(epoch), emitter) < self.stale_probability
        return _sample_draws(self, seed, epoch, receiver, emitter)[0] < self.stale_probability

    def jitter_unit(self, rng: np.random.Generator) -> float:
        """One unit-variance jitter draw of the chosen family (2 numbers from rng)."""
        if self.jitter == "gaussian":
            u, z = rng.random(), rng.standard_normal()
            return float(z)
        if self.jitter == "student-t":
            u, t = rng.random(), rng.standard_t(self.jitter_dof)
            return float(t) * math.sqrt((self.jitter_dof - 2.0) / self.jitter_dof)
        u, z = rng.random(), rng.standard_normal()
        w, k = self.mixture_tail_weight, self.mixture_tail_ratio
        core = 1.0 / math.sqrt(1.0 - w + w * k * k)
        return float(z) * core * (k if u < w else 1.0)

    # ------------------------------------------------------------------ reports

    def describe(self) -> str:
        shape = {"student-t": f"student-t nu={self.jitter_dof:g}",
                 "gaussian": "gaussian",
                 "gaussian-mixture": f"mixture {self.mixture_tail_weight:g} x "
                                     f"{self.mixture_tail_ratio:g}"}[self.jitter]
        parts = [f"uwb: jitter {self.jitter_std:.3g} m ({shape}), bias std "
                 f"{self.bias_std:.3g} m" + (f" drifting over {self.bias_drift_epochs:g} epochs"
                                             if self.bias_drift_epochs > 0 else " fixed")]
        if self.nlos_start_probability > 0:
            mats = ", ".join(m.name for m in self.materials if m.weight > 0)
            parts.append(f"NLOS episodes p_start {self.nlos_start_probability:g}, mean "
                         f"{self.nlos_mean_epochs:g} epochs ({mats})")
        if self.glitch_rate > 0:
            parts.append(f"glitches {self.glitch_rate:.2g}/sample, runs <= "
                         f"{self.glitch_max_run}, ~-{self.glitch_median:g} m")
        if self.stale_probability > 0:
            parts.append(f"stale {self.stale_probability:.0%} per {self.stale_scope}")
        if self.events:
            parts.append(f"{len(self.events)} scripted events")
        return "; ".join(parts)

    def nlos_fraction(self) -> float:
        """Stationary probability that a link is in an NLOS episode."""
        p_on, p_off = self.nlos_start_probability, 1.0 / self.nlos_mean_epochs
        return 0.0 if p_on == 0.0 else p_on / (p_on + p_off)

    # ------------------------------------------------------------------ bound

    def unit_information(self) -> float:
        """Fisher information of a location shift for the unit-variance jitter shape:
        gaussian 1; student-t (nu+1) nu / ((nu+3)(nu-2)); mixture by quadrature."""
        if self.jitter == "gaussian":
            return 1.0
        if self.jitter == "student-t":
            nu = self.jitter_dof
            return (nu + 1.0) * nu / ((nu + 3.0) * (nu - 2.0))
        return _mixture_unit_information(self.mixture_tail_weight, self.mixture_tail_ratio)

    def glitch_information(self) -> float:
        """Location information of the log-normal glitch offset: e^{2 s^2 - 2 mu} (1 + 1/s^2)."""
        s = self.glitch_log_std
        if s == 0.0:
            return math.inf
        mu = math.log(self.glitch_median)
        return math.exp(2.0 * s * s - 2.0 * mu) * (1.0 + 1.0 / (s * s))

    def fresh_information(self) -> float:
        """Expected location information of one fresh sample, genie-aided: the bias, the
        NLOS state and extra range, and which samples are glitches or reflections are known.
        Glitch and reflection samples add an independent smooth offset, so by Stam's
        inequality their information is at most 1 / (1/I_jitter + 1/I_offset)."""
        iu = self.unit_information()
        atoms = [(1.0 - self.nlos_fraction(), iu / self.jitter_std**2)]
        pn = self.nlos_fraction()
        weights = np.array([m.weight for m in self.materials], dtype=float)
        if pn > 0.0:
            nodes, wq = np.polynomial.legendre.leggauss(8)
            for m, w in zip(self.materials, weights / weights.sum(), strict=True):
                if w == 0.0:
                    continue
                lo = m.jitter_std_min or self.jitter_std
                hi = m.jitter_std_max or self.jitter_std
                stds = 0.5 * (lo + hi) + 0.5 * (hi - lo) * nodes
                i_r = math.inf if m.reflection_std == 0.0 else 1.0 / m.reflection_std**2
                for s, q in zip(stds, wq / 2.0, strict=True):
                    ij = iu / s**2
                    pr = m.reflection_probability
                    atoms.append((pn * w * q, (1.0 - pr) * ij + pr * _stam(ij, i_r)))
        ig = self.glitch_information()
        g = self.glitch_rate
        return float(sum(p * ((1.0 - g) * i + g * _stam(i, ig)) for p, i in atoms))

    def toa_information(self, distances: np.ndarray) -> np.ndarray | None:
        """(N, 2, 2) information over (d, t0), or None with stale repeats (see bound_note).

        The error does not depend on d (constant scale), so d and t0 enter only through
        r - t0 - d: both scores are -g'(e) and the matrix is I [[1, 1], [1, 1]]."""
        if self.stale_probability > 0.0:
            return None
        d = np.atleast_1d(np.asarray(distances, dtype=float))
        out = np.empty(d.shape + (2, 2))
        out[...] = self.fresh_information()
        return out

    def bound_note(self) -> str:
        if self.stale_probability > 0.0:
            return ("no bound: stale samples repeat an earlier error exactly, so samples are "
                    "not independent across epochs and a per-TOA information does not exist "
                    "(set stale_probability = 0 for a bound)")
        return ("genie-aided: per-link bias, NLOS episodes and extra ranges, glitch and "
                "reflection indicators known (valid lower bound, optimistic: a tracker must "
                "learn them; a tighter one carries the biases as static states)")


def _stam(a: float, b: float) -> float:
    """Stam: I(X + Y) <= 1 / (1/I(X) + 1/I(Y)) for independent X, Y."""
    if math.isinf(b):
        return a
    return 1.0 / (1.0 / a + 1.0 / b)


@functools.lru_cache(maxsize=64)
def _mixture_unit_information(w: float, k: float) -> float:
    if w == 0.0 or k == 1.0:
        return 1.0
    s1 = 1.0 / math.sqrt(1.0 - w + w * k * k)
    s2 = k * s1

    def integrand(x: float) -> float:
        a = (1.0 - w) * math.exp(-0.5 * (x / s1) ** 2) / s1
        b = w * math.exp(-0.5 * (x / s2) ** 2) / s2
        f = a + b
        if f <= 0.0:
            return 0.0
        fp = -x * (a / s1**2 + b / s2**2)
        return fp * fp / f / math.sqrt(2.0 * math.pi)

    from scipy import integrate  # lazy: a service start must not pay for scipy

    v, _ = integrate.quad(integrand, -40.0 * s2, 40.0 * s2, limit=400, points=[0.0])
    return float(v)


@functools.lru_cache(maxsize=4096)
def _emission_stale_u(seed: int, epoch: int, emitter: str) -> float:
    return float(keyed_rng(seed, epoch, STREAM_STALE, emitter).random())


def _sample_draws(model: UwbNoise, seed: int, epoch: int, receiver: str, emitter: str
                  ) -> tuple[float, float, float, float]:
    """(u_stale, jitter unit, u_reflection, z_reflection) of one sample, in a fixed order."""
    rng = keyed_rng(seed, epoch, STREAM_TOA, receiver, emitter)
    u_stale = float(rng.random())
    unit = model.jitter_unit(rng)
    u_refl = float(rng.random())
    z_refl = float(rng.standard_normal())
    return u_stale, unit, u_refl, z_refl


# --------------------------------------------------------------------------- schedules


@dataclass
class _LinkSchedule:
    """One link's slow processes, each generated from its own keyed stream and cached.

    Episodes: alternating LOS / NLOS sojourns (geometric: a two-state Markov chain started
    in its stationary law), drawn in keyed chunks of pairs, so the state at epoch j is a
    pure function of (seed, link, j) whatever the order of the queries. Glitches: runs
    drawn per keyed block of epochs. Bias: one keyed draw, or an AR(1) over keyed blocks."""

    model: UwbNoise
    seed: int
    receiver: str
    emitter: str

    def __post_init__(self) -> None:
        m = self.model
        z = keyed_rng(self.seed, 0, STREAM_BIAS, self.receiver, self.emitter).standard_normal()
        self.bias0 = float(m.bias_std * z)
        self.drift = np.array([self.bias0])
        self.bounds = np.zeros(0)  # episode k is NLOS on [bounds[2k], bounds[2k+1])
        self.ep_material: list[Material] = []
        self.ep_extra: list[float] = []
        self.ep_std: list[float] = []
        self.chunks = 0
        self.glitch_blocks: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        w = np.array([mt.weight for mt in m.materials], dtype=float)
        self.material_cdf = np.cumsum(w) / w.sum() if w.sum() > 0 else None

    def bias(self, epoch: int) -> float:
        m = self.model
        if m.bias_drift_epochs == 0.0 or m.bias_std == 0.0:
            return self.bias0
        from scipy import signal  # lazy: only drifting biases need it

        a = math.exp(-1.0 / m.bias_drift_epochs)
        gain = m.bias_std * math.sqrt(1.0 - a * a)
        while len(self.drift) <= epoch:
            block = len(self.drift) // _BLOCK  # drift grows by whole blocks after the first
            rng = keyed_rng(self.seed, block, STREAM_BIAS_DRIFT, self.receiver, self.emitter)
            w = gain * rng.standard_normal(_BLOCK)
            start = len(self.drift) - block * _BLOCK
            x, _ = signal.lfilter([1.0], [1.0, -a], w[start:], zi=[a * self.drift[-1]])
            self.drift = np.concatenate([self.drift, x])
        return float(self.drift[epoch])

    def episode(self, epoch: int) -> tuple[bool, Material, float, float]:
        """(nlos, material, extra range, jitter std) at `epoch` (material _LOS when LOS)."""
        m = self.model
        if m.nlos_start_probability == 0.0 or self.material_cdf is None:
            return False, _LOS, 0.0, m.jitter_std
        while self.bounds.size == 0 or self.bounds[-1] <= epoch:
            self._extend_episodes()
        k = int(np.searchsorted(self.bounds, epoch, side="right"))
        if k % 2 == 0:  # before the start of episode k // 2: LOS
            return False, _LOS, 0.0, m.jitter_std
        e = k // 2
        return True, self.ep_material[e], self.ep_extra[e], self.ep_std[e]

    def _extend_episodes(self) -> None:
        m = self.model
        # only episode() extends, and only when some material has weight > 0
        assert self.material_cdf is not None
        p_on, p_off = m.nlos_start_probability, 1.0 / m.nlos_mean_epochs
        rng = keyed_rng(self.seed, self.chunks, STREAM_NLOS, self.receiver, self.emitter)
        n = _EPISODE_CHUNK
        los = rng.geometric(p_on, n).astype(float)
        nlos = rng.geometric(p_off, n).astype(float) if p_off < 1.0 else np.ones(n)
        if self.chunks == 0 and rng.random() < p_on / (p_on + p_off):
            los[0] = 0.0  # stationary start: the link begins inside an episode
        u_mat, u_extra, u_std = rng.random(n), rng.random(n), rng.random(n)
        start = self.bounds[-1] if self.bounds.size else 0.0
        edges = start + np.cumsum(np.column_stack([los, nlos]).ravel())
        self.bounds = np.concatenate([self.bounds, edges])
        for i in range(n):
            mat = m.materials[int(np.searchsorted(self.material_cdf, u_mat[i], side="right"))]
            self.ep_material.append(mat)
            self.ep_extra.append(float(mat.extra_min + (mat.extra_max - mat.extra_min)
                                       * u_extra[i]))
            lo = mat.jitter_std_min or m.jitter_std
            hi = mat.jitter_std_max or m.jitter_std
            self.ep_std.append(float(lo + (hi - lo) * u_std[i]))
        self.chunks += 1

    def glitch(self, epoch: int) -> float:
        """The glitch offset at `epoch` (0 outside runs; the latest-starting run wins; each
        sample of a run has its own magnitude, so a run is not a stale repeat)."""
        m = self.model
        if m.glitch_rate == 0.0:
            return 0.0
        b = epoch // _BLOCK
        offset, latest = 0.0, -1
        for block in (b - 1, b):
            if block < 0:
                continue
            starts, lengths, mags = self._glitch_block(block)
            hit = (starts <= epoch) & (epoch < starts + lengths)
            if hit.any():
                i = int(np.flatnonzero(hit)[-1])
                if starts[i] > latest:
                    latest, offset = int(starts[i]), -float(mags[i, epoch - starts[i]])
        return offset

    def _glitch_block(self, block: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if block not in self.glitch_blocks:
            m = self.model
            mean_run = 0.5 * (m.glitch_max_run + 1)
            rng = keyed_rng(self.seed, block, STREAM_GLITCH, self.receiver, self.emitter)
            n = int(rng.binomial(_BLOCK, min(1.0, m.glitch_rate / mean_run)))
            starts = np.sort(rng.choice(_BLOCK, n, replace=False)) + block * _BLOCK
            lengths = rng.integers(1, m.glitch_max_run + 1, n)
            mags = m.glitch_median * np.exp(m.glitch_log_std
                                            * rng.standard_normal((n, m.glitch_max_run)))
            self.glitch_blocks[block] = (starts, lengths, mags)
        return self.glitch_blocks[block]


_LOS = Material("los")


@functools.lru_cache(maxsize=8192)
def _link_schedule(model: UwbNoise, seed: int, receiver: str, emitter: str) -> _LinkSchedule:
    return _LinkSchedule(model, seed, receiver, emitter)
