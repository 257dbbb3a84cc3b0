"""Noise models of one TOA: what is added to the true distance before dividing by c.

    toa = t_emit + measured_range / c,   measured_range = distance + range_error

Two models, each a frozen `msgspec.Struct` of parameters (every field documented, with a
default) plus the draws; every draw is a pure function of (seed, epoch, receiver, emitter)
through `keyed_rng`, so paired Monte Carlo runs and the distributed anchors see the same
noise as the offline simulator.

* `PaperNoise` ("paper"): eqs. (1)-(3) of Xu, Ding, Dasgupta (2013), exactly as this
  project always drew them: multipath n >= 0 proportional to distance (half-normal or
  uniform) plus sensing noise. Same keyed stream, same arithmetic, so the draws are
  bit-identical to the releases before this module.
* `UwbNoise` ("uwb"): a link model after the static LOS/NLOS recordings of the UTIL dataset
  (W. Zhao, A. Goudar, X. Qiao, A. P. Schoellig, "UTIL: An Ultra-wideband
  Time-difference-of-arrival Indoor Localization Dataset", IJRR 43(10):1443-1456, 2024;
  DW1000 radios, Vicon truth). The dataset states no licence: the project ships fitted
  numbers with this citation, never the data. See `UwbNoise` for where each default
  comes from and how the dataset's TDOA statistics were mapped onto single links.

Per-TOA Fisher information (for the PCRB) is `model.toa_information(distances)`: an
(N, 2, 2) array over (d, t0), the same form as `noise_info.FisherTable` (so it can be
passed as `pcrb.measurement_information(..., table=model.toa_information)`), or None where no bound
exists (`model.bound_note()` says why):
  * paper, half-normal: noise_info's exact skew-normal quadrature; paper, uniform: None (hard
    edges that move with d and t0).
  * uwb: the error does not depend on d, so both scores are -g'(e) and the matrix is
    I [[1, 1], [1, 1]] with I the location information of the jitter: gaussian 1/s^2,
    Student-t (nu+1)/((nu+3) a^2) with scale a = s sqrt((nu-2)/nu), mixture by quadrature.
    Genie-aided (bias, NLOS state and extra range, glitch/reflection indicators known),
    averaged over the stationary NLOS law; glitch and reflection samples by Stam's
    inequality I(X+Y) <= 1/(1/I(X) + 1/I(Y)) (log-normal glitch: e^{2s^2-2mu}(1+1/s^2),
    reflection 1/std^2). A valid, optimistic lower bound. None with stale repeats (errors
    repeat exactly across epochs: no per-TOA information) and none for unknown NLOS
    episodes (their state is correlated in time: no product form).

The parts: `draws` (keyed streams), `interface` (the protocol, the config error), `paper`,
`materials` and `uwb` (the two models), `config` (noise tables to a model); every name is
re-exported here.
"""

from .config import MODELS, _convert, noise_model_for, parse_paper_table, parse_uwb_table
from .draws import (
    _BLOCK,
    _EPISODE_CHUNK,
    _KIND_CODE,
    STREAM_BIAS,
    STREAM_BIAS_DRIFT,
    STREAM_EMISSION,
    STREAM_GLITCH,
    STREAM_NLOS,
    STREAM_STALE,
    STREAM_TOA,
    _entity_words,
    keyed_rng,
    unit_draws,
)
from .interface import NoiseConfigError, NoiseModel, _finite, _meta
from .materials import DEFAULT_MATERIALS, LinkState, Material, ScriptedEvent
from .paper import PaperNoise
from .uwb import (
    _LOS,
    _LOS_JITTER,
    UwbNoise,
    _emission_stale_u,
    _link_schedule,
    _LinkSchedule,
    _mixture_unit_information,
    _sample_draws,
    _stam,
)

__all__ = [
    "DEFAULT_MATERIALS", "MODELS", "STREAM_BIAS", "STREAM_BIAS_DRIFT", "STREAM_EMISSION",
    "STREAM_GLITCH", "STREAM_NLOS", "STREAM_STALE", "STREAM_TOA", "LinkState", "Material",
    "NoiseConfigError", "NoiseModel", "PaperNoise", "ScriptedEvent", "UwbNoise",
    "keyed_rng", "noise_model_for", "parse_paper_table", "parse_uwb_table", "unit_draws",
    "_BLOCK", "_EPISODE_CHUNK", "_KIND_CODE", "_LOS", "_LOS_JITTER", "_LinkSchedule",
    "_convert", "_emission_stale_u", "_entity_words", "_finite", "_link_schedule", "_meta",
    "_mixture_unit_information", "_sample_draws", "_stam",
]
