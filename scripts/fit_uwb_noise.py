"""Refit the `uwb` noise model from a local copy of the UTIL static (identification) tests.

    python scripts/fit_uwb_noise.py PATH [--out uwb_noise.toml] [--json fit.json]
                                    [--bootstrap N [--seed S]]

UTIL: W. Zhao, A. Goudar, X. Qiao, A. P. Schoellig, "UTIL: An Ultra-wideband
Time-difference-of-arrival Indoor Localization Dataset", IJRR 43(10):1443-1456, 2024
(https://utiasdsl.github.io/util-uwb-dataset/, release dataset-v1.0, dataset.7z). The data
states no licence: use a local copy, commit only the fitted numbers with the citation.

Input (PATH is the dataset's `identification-dataset` folder, or `dataset/static-dataset/`
as extracted from the repository's commit 1342e5d7, or any folder above it; each
test is one folder holding one `*_data.csv` and one `*_pose.txt`):

    los/distTest/distT{N}/            LOS, anchor 1 moved 0.5 .. 6.5 m (anchor 2, tag fixed)
    los/angleTest/angleT{N}/          LOS, anchor 1 moved in angle (anchor 2, tag fixed)
    nlos/los-data/                    LOS reference of the NLOS setup
    nlos/anTag/{material}/data{N}/    obstacle between anchor 1 and the tag
    nlos/anAn/{material}/data{N}/     obstacle between anchor 1 and anchor 2

  *_data.csv  a header row, then one row per logged sample; the column used is `tdoa12`
              (metres: d2 - d1, the tag's TDOA between anchor 2 and anchor 1); the others
              are tdoa21, snr_an1, power_dif_an1, snr_an2, power_dif_an2, an1_rx_snr,
              an1_rx_powerdif, an1_tof, an2_rx_snr, an2_rx_powerdif, an2_tof. Columns have
              different lengths; shorter ones end in empty cells.
  *_pose.txt  `an1_p,x,y,z`, `an2_p,x,y,z`, `tag_p,x,y,z` (Vicon means, metres), quaternions
              `an1_quat,qx,qy,qz,qw` ..., and in NLOS tests obstacle markers `obs_m1,x,y,z`.

What is fitted (error = tdoa12 - (|an2 - tag| - |an1 - tag|)); each logged sample is
  stale    if it repeats the previous tdoa12 exactly;
  glitch   if |error - test median| > --glitch-threshold (5 m);
  reflected (anTag only) if error - test median < -(--reflection-threshold) (1.5 m);
  outlier  if otherwise |error - test median| > --reflection-threshold (counted);
  clean    otherwise (fresh only). Per test: bias = mean of clean errors.
LOS: bias spread across tests; pooled residuals (error - test bias): Gaussian, Student-t and
2-Gaussian-mixture fits of the TDOA; constant vs distance-proportional scale (log-likelihood
difference); the paper model's log-likelihood. Then the per-link model (links independent,
tdoa = e2 - e1): the TDOA density is the self-convolution of a link's, fitted by maximum
likelihood for each family (gaussian, student-t, gaussian-mixture), chosen by AIC. The bias
spread maps 1:1 to a link when anchor 2 and the tag stay put across the LOS tests (as in
UTIL), else by 1/sqrt(2). NLOS (anTag): extra range on the blocked link -(bias - LOS
reference bias) per test, per material [min, max] (tests above --blocked-threshold become a
"<material>-blocked" entry), the blocked link's jitter sqrt(s_tdoa^2 - s_link^2), reflected
jumps (rate, mean, std). Glitches: rate per logged sample (a link's: half), runs, log-normal
magnitudes. Stale: fraction of repeated samples.

Output: a report on stdout, the `[noise.uwb]` TOML table in --out (validated by loading it
into toatrack.noise_models.UwbNoise), optionally everything as JSON. A test folder that
cannot be read is skipped with a warning and counted; no LOS test at all is an error.
--bootstrap N adds, per fitted number, its spread over N resamples of whole test folders
(with replacement, within LOS / LOS reference / anAn / each anTag material): a report table
and `bootstrap` in the JSON. It refits N times (about a fit's time each).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import optimize, signal, special, stats

KINDS = ("los", "los-ref", "antag", "anan")


@dataclass
class StaticTest:
    """One static test: its errors and flags, in logged order."""

    path: Path
    kind: str  # los | los-ref | antag | anan
    material: str  # "" for LOS
    an1: np.ndarray
    an2: np.ndarray
    tag: np.ndarray
    error: np.ndarray  # tdoa12 - true, metres
    power_dif_an1: float = math.nan
    stale: np.ndarray = field(default=None)
    glitch: np.ndarray = field(default=None)
    reflected: np.ndarray = field(default=None)

    @property
    def d1(self) -> float:
        return float(np.linalg.norm(self.an1 - self.tag))

    @property
    def d2(self) -> float:
        return float(np.linalg.norm(self.an2 - self.tag))

    outlier: np.ndarray = field(default=None)

    @property
    def clean(self) -> np.ndarray:
        return ~self.stale & ~self.glitch & ~self.reflected & ~self.outlier

    @property
    def bias(self) -> float:
        return float(self.error[self.clean].mean())


# --------------------------------------------------------------------------- reading


def classify(test_dir: Path) -> tuple[str, str] | None:
    """(kind, material) from the folder's place in the dataset's tree, or None."""
    parts = test_dir.parts
    if "nlos" in parts:
        i = parts.index("nlos")
        rest = parts[i + 1:]
        if rest and rest[0] == "los-data":
            return "los-ref", ""
        if len(rest) >= 2 and rest[0] in ("anTag", "anAn"):
            return ("antag" if rest[0] == "anTag" else "anan"), rest[1]
        return None
    if "los" in parts:
        return "los", ""
    return None


def read_pose(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        cells = [c.strip() for c in line.split(",")]
        if len(cells) in (4, 5) and cells[0]:
            out[cells[0]] = np.array([float(c) for c in cells[1:]])
    for key in ("an1_p", "an2_p", "tag_p"):
        if key not in out or out[key].shape != (3,):
            raise ValueError(f"{path.name}: no {key},x,y,z line")
    return out


def read_column(path: Path, name: str) -> np.ndarray:
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or name not in header:
            raise ValueError(f"{path.name}: no column {name!r}")
        col = header.index(name)
        vals = []
        for row in reader:
            cell = row[col].strip() if col < len(row) else ""
            try:
                vals.append(float(cell) if cell else math.nan)
            except ValueError:
                vals.append(math.nan)
    v = np.array(vals, dtype=float)
    return v[np.isfinite(v)]


def load_tests(root: Path, warn=print) -> tuple[list[StaticTest], list[str]]:
    """Every readable test under root; the second list names the skipped ones and why."""
    tests, skipped = [], []
    for csv_path in sorted(root.rglob("*_data.csv")):
        test_dir = csv_path.parent
        kind = classify(test_dir.relative_to(root) if test_dir != root else Path("."))
        if kind is None:
            kind = classify(test_dir)
        if kind is None:
            skipped.append(f"{test_dir}: not in a los/ or nlos/ folder")
            continue
        poses = sorted(test_dir.glob("*_pose.txt"))
        try:
            if len(poses) != 1:
                raise ValueError(f"expected one *_pose.txt, found {len(poses)}")
            pose = read_pose(poses[0])
            tdoa = read_column(csv_path, "tdoa12")
            if tdoa.size < 10:
                raise ValueError(f"only {tdoa.size} tdoa12 samples")
            try:
                power = read_column(csv_path, "power_dif_an1")
                power = float(power.mean()) if power.size else math.nan
            except ValueError:
                power = math.nan
        except (OSError, ValueError) as exc:
            skipped.append(f"{test_dir}: {exc}")
            continue
        an1, an2, tag = pose["an1_p"], pose["an2_p"], pose["tag_p"]
        truth = float(np.linalg.norm(an2 - tag) - np.linalg.norm(an1 - tag))
        tests.append(StaticTest(test_dir, kind[0], kind[1], an1, an2, tag, tdoa - truth,
                                power))
    for s in skipped:
        warn(f"warning: skipped {s}", file=sys.stderr)
    return tests, skipped


def flag(test: StaticTest, glitch_threshold: float, reflection_threshold: float) -> None:
    e = test.error
    test.stale = np.concatenate([[False], e[1:] == e[:-1]])
    med = np.median(e)
    test.glitch = np.abs(e - med) > glitch_threshold
    test.reflected = ((e - med < -reflection_threshold) & ~test.glitch if test.kind == "antag"
                      else np.zeros(e.size, bool))
    test.outlier = (np.abs(e - med) > reflection_threshold) & ~test.glitch & ~test.reflected


# --------------------------------------------------------------------------- densities


def t_loglik(r, dof, scale):
    return float(np.sum(stats.t.logpdf(r, dof, scale=scale)))


def mixture_em(r, iters=300):
    """2-Gaussian mixture with free means, by EM: (weights, means, stds, loglik)."""
    w = np.array([0.9, 0.1])
    mu = np.array([0.0, 0.0])
    sd = np.array([r.std() * 0.8, r.std() * 2.5])
    for _ in range(iters):
        p = w * stats.norm.pdf(r[:, None], mu, sd)
        tot = p.sum(axis=1, keepdims=True)
        g = p / tot
        n = g.sum(axis=0)
        w = n / len(r)
        mu = (g * r[:, None]).sum(axis=0) / n
        sd = np.sqrt((g * (r[:, None] - mu) ** 2).sum(axis=0) / n)
        sd = np.maximum(sd, 1e-6)
    ll = float(np.sum(np.log((w * stats.norm.pdf(r[:, None], mu, sd)).sum(axis=1))))
    order = np.argsort(sd)
    return w[order], mu[order], sd[order], ll


def _difference_density(link_pdf, r, step):
    """log density of e2 - e1 (iid links with density link_pdf) at r, on a grid."""
    half = max(float(np.max(np.abs(r))) * 1.05, 20 * step)
    x = np.arange(-half, half + step / 2, step)
    f = link_pdf(x)
    g = signal.fftconvolve(f, f[::-1]) * step  # density of e2 - e1 on 2 len - 1 points
    xg = np.arange(g.size) * step - (x.size - 1) * step
    return np.log(np.maximum(np.interp(r, xg, g), 1e-300))


def link_t_fit(r, dof0, std0):
    """ML per-link Student-t (dof, scale) from TDOA residuals r = e2 - e1."""
    step = std0 / 25.0

    def nll(p):
        dof, scale = 2.05 + math.exp(p[0]), math.exp(p[1])
        return -float(np.sum(_difference_density(lambda x: stats.t.pdf(x, dof, scale=scale),
                                                 r, step)))

    scale0 = std0 * math.sqrt((dof0 - 2) / dof0)
    res = optimize.minimize(nll, [math.log(dof0 - 2.05), math.log(scale0)],
                            method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-3})
    dof, scale = 2.05 + math.exp(res.x[0]), math.exp(res.x[1])
    return dof, scale, -res.fun


def _mix_pair_logpdf(r, w, sc, st):
    """TDOA density of two iid zero-mean link mixtures (1-w) N(0, sc^2) + w N(0, st^2)."""
    comps = [((1 - w) ** 2, 2 * sc * sc), (2 * w * (1 - w), sc * sc + st * st),
             (w * w, 2 * st * st)]
    return special.logsumexp([math.log(p) + stats.norm.logpdf(r, scale=math.sqrt(v))
                              for p, v in comps if p > 0], axis=0)


def link_mixture_fit(r, std0):
    """ML per-link zero-mean 2-mixture (w, narrow std, wide std) from TDOA residuals."""

    def unpack(p):
        w = 0.5 * special.expit(p[0])
        sc = math.exp(p[1])
        return w, sc, sc * (1.0 + math.exp(p[2]))

    def nll(p):
        return -float(np.sum(_mix_pair_logpdf(r, *unpack(p))))

    res = optimize.minimize(nll, [special.logit(0.04), math.log(std0 * 0.9), math.log(2.0)],
                            method="Nelder-Mead", options={"xatol": 1e-5, "fatol": 1e-3,
                                                           "maxiter": 4000})
    w, sc, st = unpack(res.x)
    return w, sc, st, -res.fun


def skew_normal_logpdf(e, d, sigma_p, sigma_s):
    """The paper model's link error d n + eps: half-normal (scale d sigma_p) plus
    N(0, sigma_s^2) is a skew-normal (as in toatrack.pcrb.log_density)."""
    a = d * sigma_p
    w = math.sqrt(a * a + sigma_s * sigma_s)
    lam = a / (sigma_s * w)
    return (math.log(2.0 / w) - 0.5 * math.log(2 * math.pi) - 0.5 * (e / w) ** 2
            + special.log_ndtr(lam * e))


def paper_tdoa_logpdf(r, d1, d2, sigma_p, sigma_s, step=0.002):
    """The paper model's density of e2 - e1 (two independent skew-normal links)."""
    half = max(float(np.max(np.abs(r))) * 1.05, 8 * (max(d1, d2) * sigma_p + sigma_s))
    x = np.arange(-half, half + step / 2, step)
    f1 = np.exp(skew_normal_logpdf(x, d1, sigma_p, sigma_s))
    f2 = np.exp(skew_normal_logpdf(x, d2, sigma_p, sigma_s))
    g = signal.fftconvolve(f2, f1[::-1]) * step
    xg = np.arange(g.size) * step - (x.size - 1) * step
    return np.log(np.maximum(np.interp(r, xg, g), 1e-300))


def paper_tdoa_std(d1, d2, sigma_p, sigma_s):
    v = (d1 * d1 + d2 * d2) * sigma_p**2 * (1 - 2 / math.pi) + 2 * sigma_s**2
    return math.sqrt(v)


# --------------------------------------------------------------------------- the fit


def fit(tests: list[StaticTest], *, glitch_threshold=5.0, reflection_threshold=1.5,
        blocked_threshold=2.0, paper_db=(16.0, 20.0)) -> dict:
    """Every number of the refit, as a JSON-able dict (see the module docstring)."""
    for t in tests:
        flag(t, glitch_threshold, reflection_threshold)
    los = [t for t in tests if t.kind == "los"]
    if not los:
        raise ValueError("no LOS test found (los/distTest, los/angleTest)")
    out: dict = {"tests": {k: sum(t.kind == k for t in tests) for k in KINDS}}

    # --- LOS: bias and jitter of the TDOA
    biases = np.array([t.bias for t in los])
    resid = np.concatenate([t.error[t.clean] - t.bias for t in los])
    n = resid.size
    s_t = float(resid.std())
    dof_t, _, scale_t = stats.t.fit(resid, floc=0.0)
    ll_gauss = float(np.sum(stats.norm.logpdf(resid, scale=s_t)))
    mw, mmu, msd, ll_mix = mixture_em(resid)
    fixed = (np.ptp([t.an2 for t in los], axis=0).max() < 0.02
             and np.ptp([t.tag for t in los], axis=0).max() < 0.02)
    out["los_tdoa"] = {
        "samples": int(n), "tests": len(los),
        "bias_std": float(biases.std(ddof=1)) if len(los) > 1 else 0.0,
        "bias_max_abs_dev": float(np.max(np.abs(biases - biases.mean()))),
        "anchor2_and_tag_fixed": bool(fixed),
        "gaussian_std": s_t, "gaussian_loglik": ll_gauss,
        "student_t": {"dof": float(dof_t), "scale": float(scale_t),
                      "loglik": t_loglik(resid, dof_t, scale_t)},
        "mixture": {"weights": mw.tolist(), "means": mmu.tolist(), "stds": msd.tolist(),
                    "loglik": ll_mix},
        "excess_kurtosis": float(stats.kurtosis(resid)),
    }
    # constant vs distance-proportional scale (sqrt(d1^2 + d2^2): two links of std k d_i)
    big_d = np.concatenate([np.full(int(t.clean.sum()), math.hypot(t.d1, t.d2)) for t in los])
    k = math.sqrt(float(np.mean((resid / big_d) ** 2)))
    ll_prop = float(np.sum(stats.norm.logpdf(resid, scale=k * big_d)))
    out["distance_dependence"] = {"constant_loglik": ll_gauss, "proportional_loglik": ll_prop,
                                  "constant_minus_proportional": ll_gauss - ll_prop,
                                  "proportional_k": k}
    # the paper model on the raw errors (it has no bias)
    sp, ss = 10 ** (-paper_db[0] / 20), 10 ** (-paper_db[1] / 20)
    raw = [(t, t.error[t.clean]) for t in los]
    allraw = np.concatenate([r for _, r in raw])
    ll_paper = sum(float(np.sum(paper_tdoa_logpdf(r, t.d1, t.d2, sp, ss))) for t, r in raw)
    ll_raw_gauss = float(np.sum(stats.norm.logpdf(allraw, allraw.mean(), allraw.std())))
    pstd = [paper_tdoa_std(t.d1, t.d2, sp, ss) for t in los]
    out["paper_model"] = {"multipath_db": paper_db[0], "sensing_db": paper_db[1],
                          "predicted_tdoa_std_min": min(pstd),
                          "predicted_tdoa_std_max": max(pstd),
                          "loglik_per_sample": ll_paper / allraw.size,
                          "gaussian_loglik_per_sample": ll_raw_gauss / allraw.size}

    # --- per link: iid links, tdoa = e2 - e1
    link_std_g = s_t / math.sqrt(2)
    dof0 = 4.0 + (dof_t - 4.0) / 2.0 if dof_t > 6.0 else 5.0
    l_dof, l_scale, ll_lt = link_t_fit(resid, dof0, link_std_g)
    lw, lsc, lst, ll_lm = link_mixture_fit(resid, link_std_g)
    aic = {"gaussian": 2 * 1 - 2 * ll_gauss, "student-t": 2 * 2 - 2 * ll_lt,
           "gaussian-mixture": 2 * 3 - 2 * ll_lm}
    family = min(aic, key=aic.get)
    std_of = {"gaussian": link_std_g,
              "student-t": l_scale * math.sqrt(l_dof / (l_dof - 2)),
              "gaussian-mixture": math.sqrt((1 - lw) * lsc**2 + lw * lst**2)}
    bias_link = out["los_tdoa"]["bias_std"] / (1.0 if fixed else math.sqrt(2))
    out["link"] = {"family": family, "aic": aic, "jitter_std": std_of[family],
                   "jitter_std_by_family": std_of,
                   "student_t": {"dof": l_dof, "scale": l_scale, "loglik": ll_lt},
                   "mixture": {"tail_weight": lw, "narrow_std": lsc, "wide_std": lst,
                               "loglik": ll_lm},
                   "bias_std": bias_link}
    s_link = std_of[family]

    # --- NLOS
    refs = [t for t in tests if t.kind == "los-ref"]
    ref_bias = float(np.mean([t.bias for t in refs])) if refs else 0.0
    per_test, materials = [], {}
    for t in tests:
        if t.kind not in ("antag", "anan"):
            continue
        e = t.error
        fresh = ~t.stale & ~t.glitch
        extra = -(t.bias - ref_bias)
        s_tdoa = float(e[t.clean].std())
        jit = math.sqrt(max(s_tdoa**2 - s_link**2, 0.0))
        jumps = -(e[t.reflected & ~t.stale] - np.median(e))
        per_test.append({"path": str(t.path), "kind": t.kind, "material": t.material,
                         "extra": extra, "tdoa_std": s_tdoa, "link_jitter": jit,
                         "reflections": int(jumps.size), "fresh": int(fresh.sum()),
                         "power_dif_an1": t.power_dif_an1})
        if t.kind == "antag":
            name = t.material + ("-blocked" if extra > blocked_threshold else "")
            m = materials.setdefault(name, {"extras": [], "jitters": [], "jumps": [],
                                            "fresh": 0})
            m["extras"].append(extra)
            m["jitters"].append(jit)
            m["jumps"] += jumps.tolist()
            m["fresh"] += int(fresh.sum())
    table = []
    for name, m in sorted(materials.items()):
        jit_lo, jit_hi = min(m["jitters"]), max(m["jitters"])
        wide = jit_hi > 1.25 * s_link
        jumps = np.array(m["jumps"])
        table.append({
            "name": name, "weight": 0.0 if name.endswith("-blocked") else 1.0,
            "extra_min": max(0.0, min(m["extras"])), "extra_max": max(0.0, max(m["extras"])),
            "jitter_std_min": max(jit_lo, 1e-4) if wide else 0.0,
            "jitter_std_max": jit_hi if wide else 0.0,
            "reflection_probability": jumps.size / max(m["fresh"], 1),
            "reflection_mean": float(jumps.mean()) if jumps.size else 0.0,
            "reflection_std": float(jumps.std()) if jumps.size > 1 else 0.0,
            "tests": len(m["extras"])})
    antag = [p for p in per_test if p["kind"] == "antag"]
    rho = (stats.spearmanr([p["power_dif_an1"] for p in antag], [p["extra"] for p in antag])
           if len(antag) > 2 else None)
    out["nlos"] = {"los_reference_bias": ref_bias, "reference_tests": len(refs),
                   "per_test": per_test, "materials": table,
                   "anan_max_abs_extra": max((abs(p["extra"]) for p in per_test
                                              if p["kind"] == "anan"), default=None),
                   "power_extra_spearman": None if rho is None else float(rho.statistic)}

    # --- glitches and stale repeats (all tests, logged samples)
    logged = sum(t.error.size for t in tests)
    runs, mags = [], []
    for t in tests:
        g = t.glitch.astype(int)
        edges = np.diff(np.concatenate([[0], g, [0]]))
        runs += (np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).tolist()
        mags += np.abs(t.error[t.glitch]).tolist()
    gl = int(sum(t.glitch.sum() for t in tests))
    logm = np.log(np.array(mags)) if mags else np.zeros(0)
    out["glitch"] = {"samples": gl, "logged": int(logged), "tdoa_rate": gl / logged,
                     "link_rate": gl / logged / 2.0, "runs": len(runs),
                     "max_run": max(runs, default=0), "mean_run": float(np.mean(runs))
                     if runs else 0.0, "min_value": -max(mags, default=0.0),
                     "max_value": -min(mags, default=0.0),
                     "median_magnitude": float(np.exp(logm.mean())) if mags else 0.0,
                     "log_std": float(logm.std()) if len(mags) > 1 else 0.0}
    out["stale"] = {"fraction": float(sum(t.stale.sum() for t in tests) / logged)}
    return out


def uwb_table(f: dict) -> dict:
    """The `[noise.uwb]` table (UwbNoise field names) from a fit."""
    link, g = f["link"], f["glitch"]
    tab = {"jitter": link["family"], "jitter_std": link["jitter_std"],
           "jitter_dof": link["student_t"]["dof"],
           "mixture_tail_weight": link["mixture"]["tail_weight"],
           "mixture_tail_ratio": link["mixture"]["wide_std"] / link["mixture"]["narrow_std"],
           "bias_std": link["bias_std"], "glitch_rate": g["link_rate"]}
    if g["runs"]:
        tab.update(glitch_max_run=int(g["max_run"]),
                   glitch_median=g["median_magnitude"], glitch_log_std=g["log_std"])
    tab["stale_probability"] = f["stale"]["fraction"]
    tab["materials"] = [{k: v for k, v in m.items() if k != "tests"}
                        for m in f["nlos"]["materials"]]
    return tab


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.6g}" if "e" in f"{v:.6g}" or "." in f"{v:.6g}" else f"{v:.6g}.0"
    return json.dumps(v)


def to_toml(tab: dict, f: dict) -> str:
    lt, pm = f["los_tdoa"], f["paper_model"]
    lines = [
        "# [noise.uwb] refitted by scripts/fit_uwb_noise.py from the UTIL static tests",
        "# (Zhao, Goudar, Qiao, Schoellig, IJRR 43(10), 2024). Per-link values.",
        f"# LOS: {lt['tests']} tests, {lt['samples']} clean samples; TDOA jitter "
        f"{lt['gaussian_std']:.4f} m, bias std {lt['bias_std']:.4f} m; link family "
        f"{tab['jitter']} by AIC.",
        f"# constant - proportional scale: "
        f"{f['distance_dependence']['constant_minus_proportional']:.1f} nats; paper model "
        f"{pm['loglik_per_sample']:.2f} vs Gaussian {pm['gaussian_loglik_per_sample']:.2f} "
        "nats/sample.",
        "# NLOS episode rate and length are not in static data: the defaults stay.",
        "[noise.uwb]",
    ]
    for k, v in tab.items():
        if k != "materials":
            lines.append(f"{k} = {_toml_value(v)}")
    for m in tab["materials"]:
        lines += ["", "[[noise.uwb.materials]]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in m.items()]
    return "\n".join(lines) + "\n"


def report(f: dict) -> str:
    lt, dd, pm, ln, g = (f["los_tdoa"], f["distance_dependence"], f["paper_model"], f["link"],
                         f["glitch"])
    mix = lt["mixture"]
    rows = [
        f"tests: {f['tests']}",
        f"LOS TDOA: {lt['samples']} clean samples in {lt['tests']} tests",
        f"  jitter N(0, {lt['gaussian_std']:.4f}^2); bias std {lt['bias_std']:.4f} m "
        f"(max |dev| {lt['bias_max_abs_dev']:.3f}); anchor 2 and tag fixed: "
        f"{lt['anchor2_and_tag_fixed']}",
        f"  student-t nu {lt['student_t']['dof']:.2f} scale {lt['student_t']['scale']:.4f}; "
        f"mixture {mix['weights'][0]:.3f} N({mix['means'][0]:+.4f}, {mix['stds'][0]:.4f}^2) + "
        f"{mix['weights'][1]:.3f} N({mix['means'][1]:+.4f}, {mix['stds'][1]:.4f}^2); "
        f"excess kurtosis {lt['excess_kurtosis']:.2f}",
        f"  loglik: gaussian {lt['gaussian_loglik']:.1f}, t {lt['student_t']['loglik']:.1f}, "
        f"mixture {mix['loglik']:.1f}",
        f"  constant vs distance-proportional scale: {dd['constant_minus_proportional']:+.1f} "
        "nats",
        f"  paper model ({pm['multipath_db']:g}/{pm['sensing_db']:g} dB): TDOA std "
        f"{pm['predicted_tdoa_std_min']:.3f}-{pm['predicted_tdoa_std_max']:.3f} m; "
        f"{pm['loglik_per_sample']:.3f} vs Gaussian {pm['gaussian_loglik_per_sample']:.3f} "
        "nats/sample",
        f"per link: {ln['family']} (AIC {', '.join(f'{k} {v:.1f}' for k, v in ln['aic'].items())})"
        f", jitter std {ln['jitter_std']:.4f} m, t nu {ln['student_t']['dof']:.2f}, mixture "
        f"w {ln['mixture']['tail_weight']:.3f} ratio "
        f"{ln['mixture']['wide_std'] / ln['mixture']['narrow_std']:.2f}, bias std "
        f"{ln['bias_std']:.4f} m",
        f"NLOS: LOS reference bias {f['nlos']['los_reference_bias']:+.4f} m "
        f"({f['nlos']['reference_tests']} tests); anAn max |extra| "
        f"{f['nlos']['anan_max_abs_extra']}; power/extra Spearman "
        f"{f['nlos']['power_extra_spearman']}",
    ]
    for m in f["nlos"]["materials"]:
        rows.append(f"  {m['name']:16s} extra {m['extra_min']:.3f}-{m['extra_max']:.3f} m, "
                    f"jitter {m['jitter_std_min']:.3f}-{m['jitter_std_max']:.3f}, "
                    f"reflections {m['reflection_probability']:.4f} x "
                    f"{m['reflection_mean']:.2f} +- {m['reflection_std']:.2f} m "
                    f"({m['tests']} tests)")
    rows += [f"glitches: {g['samples']} of {g['logged']} logged ({g['tdoa_rate']:.2e}; per "
             f"link {g['link_rate']:.2e}), {g['runs']} runs <= {g['max_run']}, "
             f"{g['min_value']:.0f} to {g['max_value']:.0f} m",
             f"stale: {f['stale']['fraction']:.3f} of logged samples repeat the previous one"]
    return "\n".join(rows)


def _params(f: dict) -> dict[str, float]:
    """The numbers the bootstrap tracks: the `[noise.uwb]` table's, flattened
    (materials as `materials.<name>.<field>`), and the TDOA-level LOS figures."""
    tab = uwb_table(f)
    out = {k: float(v) for k, v in tab.items() if k not in ("jitter", "materials")}
    for m in tab["materials"]:
        out.update({f"materials.{m['name']}.{k}": float(v) for k, v in m.items()
                    if k not in ("name", "weight")})
    lt = f["los_tdoa"]
    out.update({"tdoa.gaussian_std": lt["gaussian_std"], "tdoa.bias_std": lt["bias_std"],
                "tdoa.student_t_dof": lt["student_t"]["dof"],
                "tdoa.student_t_scale": lt["student_t"]["scale"],
                "tdoa.excess_kurtosis": lt["excess_kurtosis"],
                "constant_minus_proportional":
                    f["distance_dependence"]["constant_minus_proportional"]})
    for fam, v in f["link"]["jitter_std_by_family"].items():
        out[f"link.jitter_std.{fam}"] = float(v)
    return out


def bootstrap(tests: list[StaticTest], n: int, seed: int = 0, warn=print,
              **kw) -> dict:
    """Cluster bootstrap: resample whole test folders with replacement within each group
    (LOS, LOS reference, anAn, and anTag per material), refit, and give every number of
    `_params` its std and 2.5/97.5 % percentiles over the resamples (samples inside a test
    are correlated and the bias is one value per test, so tests are the unit). A material
    missing from a resample (e.g. no test above the blocked threshold) counts as absent."""
    rng = np.random.default_rng(seed)
    groups: dict[tuple[str, str], list[StaticTest]] = {}
    for t in tests:
        groups.setdefault((t.kind, t.material if t.kind == "antag" else ""), []).append(t)
    draws: dict[str, list[float]] = {}
    families: dict[str, int] = {}
    for b in range(n):
        sample = [g[i] for g in groups.values() for i in rng.integers(0, len(g), len(g))]
        try:
            fb = fit(sample, **kw)
        except (ValueError, FloatingPointError) as exc:
            warn(f"warning: bootstrap resample {b} failed: {exc}", file=sys.stderr)
            continue
        if (b + 1) % 10 == 0:
            warn(f"bootstrap: {b + 1} of {n} resamples", file=sys.stderr)
        families[fb["link"]["family"]] = families.get(fb["link"]["family"], 0) + 1
        for k, v in _params(fb).items():
            draws.setdefault(k, []).append(v)
    stats_ = {}
    for k, v in draws.items():
        a = np.array(v)
        stats_[k] = {"n": int(a.size), "std": float(a.std(ddof=1)) if a.size > 1 else math.nan,
                     "p2.5": float(np.percentile(a, 2.5)),
                     "p97.5": float(np.percentile(a, 97.5))}
    return {"resamples": n, "seed": seed, "family_counts": families, "params": stats_}


def bootstrap_report(f: dict, bs: dict) -> str:
    rows = [f"bootstrap over test folders: {bs['resamples']} resamples (seed {bs['seed']}); "
            f"link family chosen {bs['family_counts']}",
            f"  {'parameter':40s} {'fit':>10s} {'boot std':>10s} {'2.5 %':>10s} "
            f"{'97.5 %':>10s}  n"]
    for k, v in _params(f).items():
        s = bs["params"].get(k)
        if s is None:
            rows.append(f"  {k:40s} {v:10.4g} {'-':>10s}")
            continue
        rows.append(f"  {k:40s} {v:10.4g} {s['std']:10.3g} {s['p2.5']:10.4g} "
                    f"{s['p97.5']:10.4g}  {s['n']}")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("path", type=Path, help="the identification-dataset folder (or above)")
    ap.add_argument("--out", type=Path, default=Path("uwb_noise.toml"))
    ap.add_argument("--json", type=Path, default=None, help="write every fitted number")
    ap.add_argument("--glitch-threshold", type=float, default=5.0)
    ap.add_argument("--reflection-threshold", type=float, default=1.5)
    ap.add_argument("--blocked-threshold", type=float, default=2.0)
    ap.add_argument("--bootstrap", type=int, default=0, metavar="N",
                    help="N cluster-bootstrap resamples of the test folders (0: none)")
    ap.add_argument("--seed", type=int, default=0, help="the bootstrap's seed")
    args = ap.parse_args(argv)
    if not args.path.is_dir():
        print(f"error: {args.path} is not a folder", file=sys.stderr)
        return 2
    tests, skipped = load_tests(args.path)
    try:
        f = fit(tests, glitch_threshold=args.glitch_threshold,
                reflection_threshold=args.reflection_threshold,
                blocked_threshold=args.blocked_threshold)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    f["skipped"] = skipped
    if args.bootstrap > 0:
        f["bootstrap"] = bootstrap(tests, args.bootstrap, args.seed,
                                   glitch_threshold=args.glitch_threshold,
                                   reflection_threshold=args.reflection_threshold,
                                   blocked_threshold=args.blocked_threshold)
    tab = uwb_table(f)
    text = to_toml(tab, f)
    from toatrack.noise_models import parse_uwb_table
    parse_uwb_table(tomllib.loads(text)["noise"]["uwb"])  # what we write must load
    args.out.write_text(text)
    if args.json:
        args.json.write_text(json.dumps(f, indent=1, default=float))
    print(report(f))
    if args.bootstrap > 0:
        print(bootstrap_report(f, f["bootstrap"]))
    print(f"skipped {len(skipped)} test folders; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
