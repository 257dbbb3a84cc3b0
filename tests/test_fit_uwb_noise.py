"""scripts/fit_uwb_noise.py recovers known link parameters from a synthetic copy of the UTIL
static tests (the dataset's folder layout and file formats, written by this test). The
recovery tests draw and fit about 65,000 samples: slow."""

import csv
import importlib.util
import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from toatrack.noise_models import parse_uwb_table

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("fit_uwb_noise", ROOT / "scripts" /
                                              "fit_uwb_noise.py")
fit_uwb_noise = importlib.util.module_from_spec(spec)
sys.modules["fit_uwb_noise"] = fit_uwb_noise  # dataclasses look their module up
spec.loader.exec_module(fit_uwb_noise)

# the truth the synthetic files are drawn from (per link)
JITTER_STD, DOF = 0.0354, 7.0
BIAS_STD = 0.057
STALE = 0.30
GLITCH_START = 1.5e-3  # per logged TDOA sample
MATERIALS = {  # name: (extra_min, extra_max, link jitter range or None)
    "cardboard": (0.0, 0.0, None),
    "wooden-shelf": (0.04, 0.41, None),
    "metal": (0.19, 0.59, (0.05, 0.12)),
}
REFLECT = (0.02, 3.6, 0.25)  # metal: probability, mean, std (probability raised from 0.007)
N = 1600  # logged samples per test

HEADER = ["tdoa12", "tdoa21", "snr_an1", "power_dif_an1", "snr_an2", "power_dif_an2",
          "an1_rx_snr", "an1_rx_powerdif", "an1_tof", "an2_rx_snr", "an2_rx_powerdif",
          "an2_tof"]


def _t(rng, std, n):
    return std * math.sqrt((DOF - 2) / DOF) * rng.standard_t(DOF, n)


def _write_test(folder: Path, stem: str, an1, an2, tag, errors1, errors2, rng, truth):
    """One test folder: *_data.csv (tdoa12 = d2 - d1 + e2 - e1, logged with stale repeats and
    glitch runs) and *_pose.txt in the dataset's format. Records what it drew in truth."""
    folder.mkdir(parents=True)
    d12 = np.linalg.norm(an2 - tag) - np.linalg.norm(an1 - tag)
    fresh = d12 + errors2 - errors1
    glitched = np.zeros(N, bool)
    i = 0
    while i < N:  # glitch runs of 1-6 samples, large negative values
        if rng.random() < GLITCH_START:
            k = int(rng.integers(1, 7))
            fresh[i:i + k] = -51.4 * np.exp(rng.standard_normal(len(fresh[i:i + k])))
            glitched[i:i + k] = True
            i += k
        else:
            i += 1
    logged = fresh.copy()
    stale = np.zeros(N, bool)
    for j in range(1, N):  # the logger repeats the whole record
        if rng.random() < STALE:
            logged[j], stale[j] = logged[j - 1], True
    truth["logged"] += N
    with (folder / f"{stem}_data.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(HEADER)
        for j in range(N):
            other = [f"{x:.4f}" for x in rng.normal(-80, 3, len(HEADER) - 1)]
            w.writerow([repr(float(logged[j]))] + other)
        w.writerow([""] * 8 + ["1.0"] * 4)  # shorter columns end in empty cells
    lines = [f"an1_p,{an1[0]},{an1[1]},{an1[2]}", f"an2_p,{an2[0]},{an2[1]},{an2[2]}",
             f"tag_p,{tag[0]},{tag[1]},{tag[2]}", "an1_quat,0.0,0.0,0.0,1.0",
             "an2_quat,0.0,0.0,0.0,1.0", "tag_quat,0.0,0.0,0.0,1.0"]
    (folder / f"{stem}_pose.txt").write_text("\n".join(lines) + "\n")
    return logged, stale


def make_dataset(root: Path) -> dict:
    """Write the synthetic identification-dataset under root; returns what was drawn."""
    rng = np.random.default_rng(2024)
    truth = {"logged": 0, "b1": [], "extras": {}, "stale": 0}
    tag, an2 = np.array([0.0, 0.0, 1.0]), np.array([0.0, 3.2, 1.0])
    b2 = rng.normal(0, BIAS_STD)
    tests = [("distTest", f"distT{i + 1}", np.array([0.5 * (i + 1), 0.0, 1.0]))
             for i in range(13)]
    tests += [("angleTest", f"angleT{i + 1}",
               np.array([3 * math.cos(a), 3 * math.sin(a), 1.0]))
              for i, a in enumerate(np.radians(np.arange(15, 181, 15)))]
    for sub, stem, an1 in tests:  # LOS: anchor 2 and the tag stay, anchor 1 moves
        b1 = rng.normal(0, BIAS_STD)
        truth["b1"].append(b1)
        _, st = _write_test(root / "los" / sub / stem, stem, an1, an2, tag,
                            b1 + _t(rng, JITTER_STD, N), b2 + _t(rng, JITTER_STD, N), rng,
                            truth)
        truth["stale"] += int(st.sum())
    # the NLOS setup: its own geometry and biases, one LOS reference, anchor-tag obstacles
    an1n, an2n, tagn = np.array([2.0, -1.0, 0.8]), np.array([-2.0, 1.5, 0.8]), np.zeros(3)
    c1, c2 = rng.normal(0, BIAS_STD), rng.normal(0, BIAS_STD)
    _, st = _write_test(root / "nlos" / "los-data", "los-data", an1n, an2n, tagn,
                        c1 + _t(rng, JITTER_STD, N), c2 + _t(rng, JITTER_STD, N), rng, truth)
    truth["stale"] += int(st.sum())
    for name, (lo, hi, jit) in MATERIALS.items():
        for k in range(1, 5):
            extra = {1: lo, 2: hi}.get(k, float(lo + (hi - lo) * rng.random()))
            truth["extras"].setdefault(name, []).append(extra)
            std = JITTER_STD if jit is None else float(rng.uniform(*jit))
            e1 = c1 + extra + _t(rng, std, N)
            if name == "metal":
                jump = rng.random(N) < REFLECT[0]
                e1[jump] += rng.normal(REFLECT[1], REFLECT[2], int(jump.sum()))
            stem = f"{name}-anTag-data{k}"
            _, st = _write_test(root / "nlos" / "anTag" / name / f"data{k}", stem, an1n, an2n,
                                tagn, e1, c2 + _t(rng, JITTER_STD, N), rng, truth)
            truth["stale"] += int(st.sum())
        stem = f"{name}-anAn-data1"
        _, st = _write_test(root / "nlos" / "anAn" / name / "data1", stem, an1n, an2n, tagn,
                            c1 + _t(rng, JITTER_STD, N), c2 + _t(rng, JITTER_STD, N), rng,
                            truth)
        truth["stale"] += int(st.sum())
    (root / "los" / "distTest" / "broken").mkdir()  # bad input: skipped and counted
    (root / "los" / "distTest" / "broken" / "broken_data.csv").write_text("a,b\n1,2\n")
    return truth


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("util") / "identification-dataset"
    return root, make_dataset(root)


@pytest.fixture(scope="module")
def fitted(dataset, tmp_path_factory):
    root, truth = dataset
    tmp = tmp_path_factory.mktemp("out")
    out, js = tmp / "uwb.toml", tmp / "fit.json"
    rc = fit_uwb_noise.main([str(root.parent), "--out", str(out), "--json", str(js)])
    assert rc == 0
    f = json.loads(js.read_text())
    return f, out, f["skipped"], truth


@pytest.mark.slow
def test_reads_the_dataset_layout_and_skips_what_it_cannot_read(fitted):
    f, _, skipped, _ = fitted
    assert f["tests"] == {"los": 25, "los-ref": 1, "antag": 12, "anan": 3}
    assert len(skipped) == 1 and "broken" in skipped[0] and "pose" in skipped[0]


@pytest.mark.slow
def test_recovers_los_jitter_bias_and_stale_fraction(fitted):
    f, _, _, truth = fitted
    lt, link = f["los_tdoa"], f["link"]
    n = lt["samples"]
    se = JITTER_STD * math.sqrt(2) * math.sqrt(3.0 / (4 * n))  # kurtosis ~4 for the TDOA
    assert lt["gaussian_std"] == pytest.approx(JITTER_STD * math.sqrt(2), abs=4 * se)
    assert link["jitter_std"] == pytest.approx(JITTER_STD, rel=0.03)
    assert 5.0 < link["student_t"]["dof"] < 11.0  # truth 7 (the TDOA itself: about 10)
    assert lt["student_t"]["dof"] > link["student_t"]["dof"]  # a difference is less heavy
    assert link["aic"]["student-t"] < link["aic"]["gaussian"] - 50
    # bias: anchor 2 and the tag stay, so the TDOA spread is link 1's, not halved
    assert lt["anchor2_and_tag_fixed"]
    assert link["bias_std"] == pytest.approx(np.std(truth["b1"], ddof=1), abs=0.003)
    assert link["bias_std"] == pytest.approx(BIAS_STD, abs=4 * BIAS_STD / math.sqrt(48))
    assert f["distance_dependence"]["constant_minus_proportional"] > 100
    assert f["stale"]["fraction"] == pytest.approx(truth["stale"] / truth["logged"], abs=0.002)


@pytest.mark.slow
def test_recovers_materials_reflections_and_glitches(fitted):
    f, _, _, truth = fitted
    mats = {m["name"]: m for m in f["nlos"]["materials"]}
    assert set(mats) == set(MATERIALS)
    for name, extras in truth["extras"].items():
        assert mats[name]["extra_min"] == pytest.approx(max(0.0, min(extras)), abs=0.012)
        assert mats[name]["extra_max"] == pytest.approx(max(extras), abs=0.012)
    assert mats["cardboard"]["jitter_std_max"] == 0.0  # LOS-like
    lo, hi = MATERIALS["metal"][2]
    assert lo - 0.01 < mats["metal"]["jitter_std_min"] <= mats["metal"]["jitter_std_max"] < \
        hi + 0.01
    m = mats["metal"]
    assert m["reflection_probability"] == pytest.approx(REFLECT[0], rel=0.2)
    assert m["reflection_mean"] == pytest.approx(REFLECT[1], abs=0.08)
    assert m["reflection_std"] == pytest.approx(REFLECT[2], rel=0.25)
    assert mats["wooden-shelf"]["reflection_probability"] == 0.0
    assert f["nlos"]["anan_max_abs_extra"] < 0.01  # an obstacle between anchors: nothing
    g = f["glitch"]
    assert g["max_run"] <= 6 + 8 and g["runs"] > 20  # runs of 1-6, stretched by repeats
    assert g["min_value"] < -20 and g["max_value"] < -5.0
    assert g["median_magnitude"] == pytest.approx(51.4, rel=0.35)
    assert g["link_rate"] == pytest.approx(g["tdoa_rate"] / 2)


@pytest.mark.slow
def test_writes_a_uwb_table_that_loads(fitted):
    f, out, _, _ = fitted
    text = out.read_text()
    assert "[noise.uwb]" in text and "IJRR" in text
    u = parse_uwb_table(tomllib.loads(text)["noise"]["uwb"])
    assert u.jitter == f["link"]["family"]
    assert u.bias_std == pytest.approx(f["link"]["bias_std"], rel=1e-5)
    assert {m.name for m in u.materials} == set(MATERIALS)


def test_no_los_test_is_an_error(tmp_path, capsys):
    (tmp_path / "nlos" / "los-data").mkdir(parents=True)
    assert fit_uwb_noise.main([str(tmp_path), "--out", str(tmp_path / "x.toml")]) == 1
    assert "no LOS test" in capsys.readouterr().err


def test_the_paper_density_is_pcrbs():
    from toatrack import pcrb
    e = np.linspace(-1.0, 2.0, 61)
    for d in (0.5, 3.0, 6.5):
        assert np.allclose(fit_uwb_noise.skew_normal_logpdf(e, d, 0.158, 0.1),
                           pcrb.log_density(e, d, 0.158, 0.1), atol=1e-12)
    # its TDOA spread for the UTIL distance test (d2 = 3.2 m, d1 = 0.5 .. 6.5 m)
    stds = [fit_uwb_noise.paper_tdoa_std(d1, 3.2, 0.158, 0.1) for d1 in (0.5, 6.5)]
    assert stds == pytest.approx([0.340, 0.706], abs=0.002)


@pytest.mark.slow
def test_bootstrap_resamples_whole_tests_within_their_groups(dataset):
    root, truth = dataset
    tests, _ = fit_uwb_noise.load_tests(root, warn=lambda *a, **k: None)
    bs = fit_uwb_noise.bootstrap(tests, 4, seed=3, warn=lambda *a, **k: None)
    assert bs["resamples"] == 4 and sum(bs["family_counts"].values()) == 4
    p = bs["params"]
    # every material keeps its tests in every resample (resampled within the material)
    assert all(p[f"materials.{m}.extra_max"]["n"] == 4 for m in MATERIALS)
    # the bias spread is one value per test: 25 tests, its standard error ~ 0.057/sqrt(48)
    assert 0.0 < p["bias_std"]["std"] < 0.03
    assert p["bias_std"]["p2.5"] <= p["bias_std"]["p97.5"]
    # a material drawn from 4 tests resamples to its own extremes: within [min, max] of truth
    lo, hi = min(truth["extras"]["wooden-shelf"]), max(truth["extras"]["wooden-shelf"])
    s = p["materials.wooden-shelf.extra_max"]
    assert lo - 0.012 <= s["p2.5"] <= s["p97.5"] <= hi + 0.012
