"""Noise models: the paper model draws exactly what it always drew; the uwb link model's
draws are pure functions of their key and, sampled as TDOA between anchor pairs the way the
UTIL static tests measure them, reproduce the fitted jitter, bias spread, NLOS extra ranges,
reflections, glitches and stale repeats; its per-TOA Fisher information is right."""

import hashlib
import math
import random

import msgspec
import numpy as np
import pytest
from scipy import integrate, stats

from toatrack import noise_models as nm
from toatrack.measurement import MeasurementModel, keyed_rng, unit_draws
from toatrack.noise_models import (
    NoiseConfigError,
    PaperNoise,
    ScriptedEvent,
    UwbNoise,
    noise_model_for,
    parse_paper_table,
    parse_uwb_table,
)
from toatrack.scenario import NoiseSpec, ScenarioError, bundled_scenarios, load_scenario

T0 = "target/0"

# --------------------------------------------------------------------------- paper model

# MeasurementModel.toa of main before noise_models existed (commit a4b2948), float.hex:
# (distribution, multipath_db, sensing_db, c, seed, epoch, receiver, emitter, x, y, t_emit)
MAIN_TOAS = [
    (("half-normal", 16.0, 20.0, 1.0, 0, 0, "anchor/0", T0, (3.0, 4.0), (0.0, 0.0), 0.0),
     "0x1.684f0ca4e66ccp+2"),
    (("half-normal", 16.0, 20.0, 1.0, 0, 17, "anchor/12", "mobile/1", (-18.0, -17.0),
      (2.5, -1.25), 17.3), "0x1.7edf0b03fc4f0p+5"),
    (("half-normal", 16.0, 20.0, 1.0, 0, 99, "mobile/0", T0, (1.0, 2.0, 3.0),
      (-4.0, 0.5, 2.0), 1e4), "0x1.38b025885c6b9p+13"),
    (("uniform", 15.0, 20.0, 1.0, 7, 0, "anchor/0", T0, (3.0, 4.0), (0.0, 0.0), 0.0),
     "0x1.aee52ca86568ap+2"),
    (("uniform", 15.0, 20.0, 1.0, 7, 17, "anchor/12", "mobile/1", (-18.0, -17.0),
      (2.5, -1.25), 17.3), "0x1.bd992f127535ap+5"),
    (("uniform", 15.0, 20.0, 1.0, 7, 99, "mobile/0", T0, (1.0, 2.0, 3.0), (-4.0, 0.5, 2.0),
      1e4), "0x1.38c4265e414a0p+13"),
    (("half-normal", 10.0, 30.0, 299792458.0, 123, 0, "anchor/0", T0, (3.0, 4.0),
      (0.0, 0.0), 0.0), "0x1.3fd487a1fb34cp-26"),
    (("half-normal", 10.0, 30.0, 299792458.0, 123, 17, "anchor/12", "mobile/1",
      (-18.0, -17.0), (2.5, -1.25), 17.3), "0x1.14ccccea98f0dp+4"),
    (("half-normal", 10.0, 30.0, 299792458.0, 123, 99, "mobile/0", T0, (1.0, 2.0, 3.0),
      (-4.0, 0.5, 2.0), 1e4), "0x1.388000000299bp+13"),
]

# sha256 over 30 epochs of MeasurementModel.epoch_data of the code before noise_models.py
# (f39b6e7^), each TOA to 11 significant digits: numpy's SIMD math differs in the last bit
# between CPUs (AVX-512 or not), so a bit-exact digest held on one machine only
MAIN_DIGESTS = {
    ("example1", 0): "c9f24ec9d5c25ae36d30769fb957e73f7fc74eaa051fa6c290a3ca95f51a12f5",
    ("example3", 4): "b99db25ea5026b15b1b2edc8f2abb532d24d4add97e77967dc5810182f5b2959",
    ("example5", 11): "d2f94e0cba00c844db7d544393548e9a29611ef8903b687d0afb912848225f46",
}


def _main_toa(seed, noise, c, epoch, receiver, emitter, x, y, t_emit):
    """MeasurementModel.toa as main wrote it (the reference the paper model must equal)."""
    rng = keyed_rng(seed, epoch, 1, receiver, emitter)
    m_unit, s_unit = unit_draws(noise.distribution, rng)
    d = float(np.linalg.norm(np.asarray(x) - np.asarray(y)))
    n = noise.sigma_p * m_unit
    eps = noise.sigma_s * s_unit
    return t_emit + (d * (1.0 + n) + eps) / c


@pytest.mark.parametrize("key,hexval", MAIN_TOAS)
def test_paper_model_reproduces_mains_toas_bit_for_bit(key, hexval):
    dist, mp, ss, c, seed, j, rx, em, x, y, t = key
    m = MeasurementModel(seed, NoiseSpec(mp, ss, dist, 2.0), c)
    assert isinstance(m.channel, PaperNoise)
    assert m.toa(j, rx, em, np.array(x), np.array(y), t).hex() == hexval


def test_paper_model_equals_mains_formula_on_random_keys():
    rnd = random.Random(3)
    for _ in range(400):
        dist = rnd.choice(["half-normal", "uniform"])
        noise = NoiseSpec(rnd.uniform(5, 30), rnd.uniform(5, 30), dist, 2.0)
        c = rnd.choice([1.0, 343.0, 299_792_458.0])
        seed, j = rnd.randrange(10_000), rnd.randrange(100_000)
        rx = rnd.choice(["anchor/", "mobile/"]) + str(rnd.randrange(50))
        em = rnd.choice([T0, "mobile/" + str(rnd.randrange(4))])
        x, y = np.array([rnd.uniform(-50, 50) for _ in range(3)]), np.zeros(3)
        t = rnd.uniform(0, 1e4)
        got = MeasurementModel(seed, noise, c).toa(j, rx, em, x, y, t)
        assert got == _main_toa(seed, noise, c, j, rx, em, x, y, t)


def _epoch_digest(name, seed, epochs=30):
    sc = load_scenario(name)
    m = MeasurementModel.from_scenario(sc, seed=seed)
    h = hashlib.sha256()
    rng = np.random.default_rng(5)
    for j in range(epochs):
        emitters = {T0: rng.uniform(-20, 20, sc.dimension)}
        for k in sc.mobile_ids:
            emitters[k] = rng.uniform(-20, 20, sc.dimension)
        t = {e: m.emission_time(j, e, float(j)) for e in emitters}
        data = m.epoch_data(j, float(j), sc.anchor_positions(), emitters, t, T0)
        for s in data.samples:
            h.update(f"{s.receiver}{s.emitter}{float(s.toa):.10e}".encode())
    return h.hexdigest()


@pytest.mark.parametrize("name,seed", list(MAIN_DIGESTS))
def test_paper_model_epochs_hash_like_main(name, seed):
    assert _epoch_digest(name, seed) == MAIN_DIGESTS[(name, seed)]


def test_paper_noise_matches_noise_spec_and_table():
    spec = NoiseSpec(14.0, 22.0, "uniform", 2.0)
    p = noise_model_for(spec)
    assert p == PaperNoise(14.0, 22.0, "uniform")
    assert (p.sigma_p, p.sigma_s) == (spec.sigma_p, spec.sigma_s)
    assert parse_paper_table({"multipath_db": 14, "sensing_db": 22, "distribution": "uniform",
                              "emission_time_std": 2.0}) == p
    assert "uniform" in p.describe()
    assert p.toa_information([1.0, 2.0]) is None and "hard edges" in p.bound_note()
    from toatrack import pcrb
    hn = PaperNoise()
    assert np.allclose(hn.toa_information([3.0])[0],
                       pcrb.toa_information_exact(3.0, hn.sigma_p, hn.sigma_s), rtol=1e-3)


# --------------------------------------------------------------------------- uwb: config


def test_uwb_defaults_are_the_documented_fit():
    u = UwbNoise()
    assert u.jitter == "student-t" and u.jitter_dof == 5.4  # refit on the static tests
    assert u.jitter_std == pytest.approx(0.050 / math.sqrt(2), abs=5e-4)
    assert u.bias_std == 0.057  # one link's spread: anchor 2 and the tag stay fixed
    assert u.glitch_rate == pytest.approx(3.8e-5 / 2)
    metal = {m.name: m for m in u.materials}["metal"]
    assert (metal.extra_min, metal.extra_max) == (0.19, 0.59)
    assert (metal.reflection_probability, metal.reflection_mean) == (0.007, 3.6)
    for field in msgspec.inspect.type_info(UwbNoise).fields:  # every field documented
        assert field.default is not msgspec.NODEFAULT or field.default_factory
        assert field.type.extra_json_schema["description"]


@pytest.mark.parametrize("table,field", [
    ({"jitter_std": -0.1}, "noise.uwb.jitter_std"),
    ({"jitter_std": float("nan")}, "noise.uwb.jitter_std"),
    ({"jiter_std": 0.1}, "noise.uwb.jiter_std"),
    ({"jitter": "cauchy"}, "noise.uwb.jitter"),
    ({"jitter_dof": 2.0}, "noise.uwb.jitter_dof"),
    ({"glitch_max_run": 2.5}, "noise.uwb.glitch_max_run"),
    ({"stale_probability": 1.0}, "noise.uwb.stale_probability"),
    ({"materials": [{"name": "brick", "extra_min": 0.3, "extra_max": 0.1}]},
     "noise.uwb.materials[0]"),
    ({"materials": [{"name": "brick", "extra": 0.3}]}, "noise.uwb.materials[0].extra"),
    ({"materials": [{"name": "x", "reflection_mean": float("inf")}]},
     "noise.uwb.materials[0]"),
    ({"nlos_start_probability": 0.1, "materials": [{"name": "x", "weight": 0.0}]},
     "noise.uwb"),
    ({"events": [{"receiver": "tower/1", "emitter": T0}]}, "noise.uwb.events[0]"),
])
def test_bad_uwb_tables_name_the_field(table, field):
    with pytest.raises(NoiseConfigError) as err:
        parse_uwb_table(table)
    assert err.value.field == field
    assert str(err.value).startswith(field + ": ")


def test_noise_model_for_reads_the_model_choice():
    class Spec:
        model = "uwb"
        uwb = {"jitter_std": 0.05}
    assert noise_model_for(Spec()) == UwbNoise(jitter_std=0.05)
    Spec.uwb = UwbNoise(bias_std=0.0)
    assert noise_model_for(Spec()) is Spec.uwb
    Spec.model = "gauss"
    with pytest.raises(NoiseConfigError, match="noise.model"):
        noise_model_for(Spec())


# --------------------------------------------------------------------------- uwb: draws

BUSY = UwbNoise(nlos_start_probability=0.05, nlos_mean_epochs=20.0, glitch_rate=0.01,
                bias_drift_epochs=300.0, stale_probability=0.3)


@pytest.mark.parametrize("scope", ["emission", "link"])
def test_uwb_draws_are_pure_functions_of_their_key(scope):
    model = msgspec.structs.replace(BUSY, stale_scope=scope)
    keys = [(s, j, f"anchor/{a}", e) for s in (1, 2) for j in (0, 1, 7, 1500, 3000, 2999)
            for a in (0, 3) for e in (T0, "mobile/0")]
    nm._link_schedule.cache_clear()
    nm._emission_stale_u.cache_clear()
    first = {k: model.range_error(*k, 1.0) for k in keys}
    for order in range(3):
        nm._link_schedule.cache_clear()
        nm._emission_stale_u.cache_clear()
        shuffled = keys[:]
        random.Random(order).shuffle(shuffled)
        assert {k: model.range_error(*k, 5.0) for k in shuffled} == first
    assert len(set(first.values())) > len(first) * 0.6  # links, seeds and epochs differ


def test_measurement_model_adds_the_uwb_error_to_the_distance():
    u = UwbNoise()
    m = MeasurementModel(4, NoiseSpec(16, 20, "half-normal", 2.0), 299_792_458.0, channel=u)
    x, y = np.array([3.0, 4.0, 1.0]), np.array([0.0, 0.0, 1.0])
    toa = m.toa(9, "anchor/1", T0, x, y, 2.5)
    assert (toa - 2.5) * 299_792_458.0 == pytest.approx(
        5.0 + u.range_error(4, 9, "anchor/1", T0), abs=1e-6)
    assert u.measured_range(4, 9, "anchor/1", T0, 5.0) == 5.0 + u.range_error(4, 9, "anchor/1",
                                                                                T0)


def test_stale_samples_repeat_the_previous_error():
    u = UwbNoise(glitch_rate=0.0, stale_probability=0.5, stale_scope="link")
    states = [u.link_state(2, j, "anchor/1", T0) for j in range(400)]
    assert not states[0].stale
    for j in range(1, 400):
        if states[j].stale:
            assert states[j].error == states[j - 1].error
            assert states[j].source_epoch == states[j - 1].source_epoch
        else:
            assert states[j].source_epoch == j
    frac = np.mean([s.stale for s in states])
    assert abs(frac - 0.5) < 4 * math.sqrt(0.25 / 400)


def test_scripted_events_add_their_offset_on_their_link_only():
    ev = (ScriptedEvent("anchor/2", T0, start_epoch=10, epochs=30, offset=0.4),
          ScriptedEvent("anchor/5", T0, start_epoch=3, epochs=1, offset=-300.0))
    base = UwbNoise(stale_probability=0.0, glitch_rate=0.0)
    scripted = msgspec.structs.replace(base, events=ev)
    for j in range(50):
        for a in range(6):
            d = scripted.range_error(1, j, f"anchor/{a}", T0) - base.range_error(
                1, j, f"anchor/{a}", T0)
            want = 0.4 if (a == 2 and 10 <= j < 40) else (-300.0 if (a, j) == (5, 3) else 0)
            assert d == pytest.approx(want, abs=1e-12)


# --------------------------------------------------------------------------- uwb: bound


def test_student_t_information_matches_quadrature_and_the_pcrb_wiring():
    u = UwbNoise(stale_probability=0.0, glitch_rate=0.0)
    s = u.jitter_std * math.sqrt((u.jitter_dof - 2) / u.jitter_dof)
    dist = stats.t(u.jitter_dof, scale=s)

    def score2(e):
        h = 1e-7
        g = (dist.logpdf(e + h) - dist.logpdf(e - h)) / (2 * h)
        return g * g * dist.pdf(e)

    quad, _ = integrate.quad(score2, -60 * s, 60 * s, limit=400)
    assert u.fresh_information() == pytest.approx(quad, rel=1e-5)
    info = u.toa_information([1.0, 7.0])
    assert info.shape == (2, 2, 2) and np.allclose(info, quad * np.ones((2, 2, 2)), rtol=1e-5)
    # pcrb.measurement_information takes it in place of its FisherTable
    from toatrack import pcrb
    x = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 8.0], [10.0, 8.0]])
    y = np.array([3.0, 5.0])
    got = pcrb.measurement_information(y, x, sigma_p=0.1, sigma_s=0.1, t0_std=0.0,
                                       table=u.toa_information)
    units = (y - x) / np.linalg.norm(y - x, axis=1)[:, None]
    assert np.allclose(got, quad * units.T @ units, rtol=1e-5)


def test_mixture_and_glitch_information_match_quadrature():
    u = UwbNoise(jitter="gaussian-mixture", stale_probability=0.0, glitch_rate=0.0)
    w, k = u.mixture_tail_weight, u.mixture_tail_ratio
    c = 1.0 / math.sqrt(1 - w + w * k * k)
    mix = [(1 - w, stats.norm(scale=c)), (w, stats.norm(scale=c * k))]
    rng = np.random.default_rng(0)
    z = np.where(rng.random(400_000) < w, c * k, c) * rng.standard_normal(400_000)
    f = sum(p * d.pdf(z) for p, d in mix)
    fp = sum(-p * z / d.std() ** 2 * d.pdf(z) for p, d in mix)
    mc = np.mean((fp / f) ** 2)  # Monte Carlo E[score^2]
    assert u.unit_information() == pytest.approx(mc, rel=0.02)
    assert 1.0 < u.unit_information() < 1.5  # heavier tails than a Gaussian: more information
    g = UwbNoise(glitch_log_std=0.7, glitch_median=30.0)
    ln = stats.lognorm(0.7, scale=30.0)
    quad, _ = integrate.quad(lambda m: ((1 + (math.log(m) - math.log(30)) / 0.49) / m) ** 2
                             * ln.pdf(m), 0, np.inf, limit=400)
    assert g.glitch_information() == pytest.approx(quad, rel=1e-6)


def test_bound_exists_only_without_stale_repeats_and_outliers_lower_it():
    assert UwbNoise().toa_information([1.0]) is None  # default: 30 % stale
    assert "stale" in UwbNoise().bound_note()
    clean = UwbNoise(stale_probability=0.0, glitch_rate=0.0)
    dirty = msgspec.structs.replace(clean, glitch_rate=0.01, nlos_start_probability=0.02)
    assert 0 < dirty.fresh_information() < clean.fresh_information()


# --------------------------------------------------------------------------- draft scenarios


def _uwb_scenarios():
    return [n for n in bundled_scenarios() if n.startswith("uwb-")]


def test_there_are_uwb_scenarios_in_2d_and_3d():
    scs = [load_scenario(n) for n in _uwb_scenarios()]
    assert {sc.dimension for sc in scs} == {2, 3}
    assert all(sc.noise.model == "uwb" for sc in scs)


@pytest.mark.parametrize("name", _uwb_scenarios())
def test_uwb_scenarios_load_with_a_valid_uwb_table(name):
    sc = load_scenario(name)
    uwb = noise_model_for(sc.noise)
    assert isinstance(uwb, UwbNoise)
    assert uwb.stale_probability == 0.0 or "glitch" in sc.name
    assert len(sc.anchors) == 8 and len(sc.mobiles) == 1


def test_uwb_noise_table_errors_name_the_field():
    with pytest.raises(ScenarioError) as err:
        load_scenario("uwb-room-los", ["noise.uwb.jiter_std=0.1"])
    assert err.value.field == "noise.uwb.jiter_std"
    with pytest.raises(ScenarioError) as err:
        load_scenario("uwb-room-los", ["noise.multipath_db=16"])
    assert err.value.field == "noise.multipath_db"
    with pytest.raises(ScenarioError) as err:
        load_scenario("example1", ["noise.uwb.jitter_std=0.1"])
    assert err.value.field == "noise.uwb"


# --------------------------------------------------------------------------- statistics
# Sampled the way the UTIL static tests measure: tdoa12 = d2 - d1 between anchor 1 and
# anchor 2 for a static tag, error = measured - true = e2 - e1.


def _tdoa(model, seed, a1, a2, epochs, emitter=T0):
    e1 = np.array([model.range_error(seed, j, a1, emitter) for j in epochs])
    e2 = np.array([model.range_error(seed, j, a2, emitter) for j in epochs])
    return e2 - e1


@pytest.mark.slow
def test_los_tdoa_jitter_is_the_fitted_one_and_heavy_tailed():
    u = UwbNoise()  # the fitted defaults, glitches and stale repeats included
    r = np.concatenate([_tdoa(u, s, "anchor/1", "anchor/2", range(10_000)) for s in (1, 2)])
    r = r[np.abs(r - np.median(r)) < 1.0]  # glitches out, as the fit did
    runs = [r[: len(r) // 2], r[len(r) // 2:]]
    resid = np.concatenate([x - x.mean() for x in runs])  # each run has its own bias
    n_eff = len(resid) * (1 - u.stale_probability)  # repeats add no new samples
    se = 0.050 * math.sqrt((stats.kurtosis(resid) + 2) / (4 * n_eff))
    assert abs(resid.std() - 0.050) < 4 * se  # TDOA jitter N(0, 0.050^2) (issue 11)
    # shape: the quantiles of the refitted TDOA Student-t (nu = 7.66, scale 0.0422) within 5 %
    for q in (0.75, 0.95, 0.99):
        assert np.quantile(resid, q) == pytest.approx(stats.t.ppf(q, 7.66) * 0.0422, rel=0.05)
    # heavier tails than the Gaussian of the same std (measured: 2.6x)
    assert np.mean(np.abs(resid) > 0.15) > 2.0 * 2 * stats.norm.sf(3.0)


@pytest.mark.slow
def test_los_jitter_does_not_grow_with_distance():
    u = UwbNoise(stale_probability=0.0, glitch_rate=0.0)
    m = MeasurementModel(3, NoiseSpec(16, 20, "half-normal", 2.0), 1.0, channel=u)
    tag, a2 = np.zeros(3), np.array([0.0, 3.2, 0.0])
    stds = []
    for d1 in (0.5, 6.5):
        a1 = np.array([d1, 0.0, 0.0])
        td = np.array([m.toa(j, "anchor/2", T0, a2, tag, 0.0) - m.toa(j, "anchor/1", T0, a1,
                                                                      tag, 0.0)
                       for j in range(6000)]) - (3.2 - d1)
        stds.append(td.std())
    se = 0.050 / math.sqrt(2 * 6000) * 1.3
    assert abs(stds[0] - stds[1]) < 4 * se  # the paper's model: 0.34 vs 0.71 m here


@pytest.mark.slow
def test_bias_spread_across_geometries_is_one_links():
    """The dataset's LOS tests keep anchor 2 and the tag fixed and move anchor 1: the spread
    of the per-test TDOA bias is the spread of one link's bias (0.057 m)."""
    u = UwbNoise(stale_probability=0.0, glitch_rate=0.0)
    n_geo, n_ep = 300, 40
    means = np.array([_tdoa(u, 7, f"anchor/{i}", "anchor/0", range(n_ep)).mean()
                      for i in range(1, n_geo + 1)])
    spread2 = means.var(ddof=1) - 2 * u.jitter_std**2 / n_ep  # remove the means' own noise
    se = 0.057 / math.sqrt(2 * (n_geo - 1))
    assert abs(math.sqrt(spread2) - 0.057) < 4 * se
    # the whole-pair spread (both links redrawn) is sqrt(2) larger: not what was measured
    pairs = np.array([_tdoa(u, s, "anchor/1", "anchor/0", range(n_ep)).mean()
                      for s in range(100, 100 + n_geo)])
    assert pairs.std() > 1.25 * means.std()


@pytest.mark.slow
def test_nlos_episodes_shift_the_tdoa_by_the_material_extra_range():
    u = UwbNoise(nlos_start_probability=0.04, nlos_mean_epochs=40.0, glitch_rate=0.0,
                 stale_probability=0.0,
                 materials=tuple(m for m in nm.DEFAULT_MATERIALS if m.name != "metal"))
    per_material = {}
    table = {m.name: m for m in u.materials}
    for link in range(1, 7):
        a1 = f"anchor/{link}"
        states = [u.link_state(11, j, a1, T0) for j in range(3000)]
        ref = [u.link_state(11, j, "anchor/0", T0) for j in range(3000)]
        td = np.array([r.error - s.error for s, r in zip(states, ref, strict=True)])
        los = np.array([not s.nlos and not r.nlos for s, r in zip(states, ref, strict=True)])
        base = td[los].mean()  # the pair's LOS bias
        j = 0
        while j < 3000:  # one estimate per episode of link 1 with link 2 in LOS
            if states[j].nlos and not ref[j].nlos:
                k = j
                while k < 3000 and states[k].extra == states[j].extra and not ref[k].nlos:
                    k += 1
                if k - j >= 10:
                    shift = -(td[j:k].mean() - base)  # tdoa12 = d2 - d1: extra on d1
                    s1 = max(u.jitter_std, table[states[j].material].jitter_std_max)
                    assert shift == pytest.approx(states[j].extra, abs=4 * math.hypot(
                        s1, u.jitter_std) / math.sqrt(k - j) + 0.02)
                    per_material.setdefault(states[j].material, []).append(shift)
                j = k
            else:
                j += 1
    assert set(per_material) >= {"cardboard", "plastic", "wooden-shelf", "wooden-cabinet"}
    for name, shifts in per_material.items():
        m = table[name]
        tol = 0.03 + 4 * (m.extra_max - m.extra_min) / math.sqrt(12 * len(shifts))
        assert np.mean(shifts) == pytest.approx(0.5 * (m.extra_min + m.extra_max), abs=tol)
        assert min(shifts) > m.extra_min - 0.05 and max(shifts) < m.extra_max + 0.05


@pytest.mark.slow
def test_metal_episodes_jitter_and_reflect_as_fitted():
    metal = {m.name: m for m in nm.DEFAULT_MATERIALS}["metal"]
    los = UwbNoise(glitch_rate=0.0, stale_probability=0.0)
    u = msgspec.structs.replace(los, nlos_start_probability=1.0, nlos_mean_epochs=1e6,
                                materials=(metal,))  # one metal episode for the whole run
    jumps, n, tdoa_stds = [], 0, []
    for seed in range(6):
        st = [u.link_state(seed, j, "anchor/1", T0) for j in range(4000)]
        ref = np.array([los.range_error(seed, j, "anchor/9", T0) for j in range(4000)])
        td = ref - np.array([s.error for s in st])  # only link 1 is blocked
        assert all(s.nlos and s.material == "metal" for s in st)
        med = np.median(td)
        jump = td - med < -1.5
        jumps += list(-(td[jump] - med))
        n += len(td)
        tdoa_stds.append(td[~jump].std())
    rate = len(jumps) / n
    assert rate == pytest.approx(0.007, abs=4 * math.sqrt(0.007 / n))
    assert np.mean(jumps) == pytest.approx(3.6, abs=4 * 0.25 / math.sqrt(len(jumps)) + 0.02)
    assert np.std(jumps) == pytest.approx(0.25, rel=0.25)
    assert all(0.06 - 0.006 < s < 0.13 + 0.006 for s in tdoa_stds)  # metal TDOA jitter


@pytest.mark.slow
def test_glitches_and_stale_repeats_as_tdoa():
    u = UwbNoise(glitch_rate=0.005)  # 260x the fitted rate, so that there are enough
    td = np.concatenate([_tdoa(u, s, "anchor/1", "anchor/2", range(8000)) for s in (1, 2)])
    glitch = np.abs(td - np.median(td)) > 5.0
    # a TDOA glitches when either link does; stale emissions repeat both links' glitches
    assert glitch.mean() == pytest.approx(2 * 0.005, rel=0.3)
    mags = np.abs(td[glitch])
    assert np.median(mags) == pytest.approx(51.4, rel=0.35)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], glitch, [0]]))))[::2]
    # runs of 1..glitch_max_run epochs, stretched by stale repeats
    mean_run = (1 + u.glitch_max_run) / 2 / (1 - u.stale_probability)
    assert runs.max() <= u.glitch_max_run / (1 - u.stale_probability) + 6
    assert 0.7 * mean_run < runs.mean() < 1.5 * mean_run
    repeats = np.mean(td[1:] == td[:-1])  # the dataset's 29 % exactly repeated records
    p = u.stale_probability
    assert repeats == pytest.approx(p, abs=4 * math.sqrt(p * (1 - p) / len(td)))
    link = msgspec.structs.replace(u, stale_scope="link", glitch_rate=0.0)
    td = _tdoa(link, 3, "anchor/1", "anchor/2", range(8000))
    assert np.mean(td[1:] == td[:-1]) == pytest.approx(u.stale_probability**2,
                                                       abs=0.015)  # p^2


def test_bias_drift_keeps_the_fitted_spread_and_its_correlation_time():
    u = UwbNoise(bias_drift_epochs=300.0)
    b = np.array([[nm._link_schedule(u, 5, f"anchor/{i}", T0).bias(j) for j in (0, 300, 5000)]
                  for i in range(400)])
    se = 0.057 / math.sqrt(2 * 400)
    assert b[:, 2].std() == pytest.approx(0.057, abs=4 * se)  # stationary: still 0.057
    rho = np.corrcoef(b[:, 0], b[:, 1])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0), abs=4 * (1 - math.exp(-2)) / math.sqrt(400))
    assert abs(np.corrcoef(b[:, 0], b[:, 2])[0, 1]) < 4 / math.sqrt(400)
    fixed = UwbNoise()
    assert {nm._link_schedule(fixed, 5, "anchor/1", T0).bias(j) for j in (0, 9, 5000)} == {
        nm._link_schedule(fixed, 5, "anchor/1", T0).bias(0)}
