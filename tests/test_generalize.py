"""benchmarks/generalize.py on a tiny run (its code path, not its numbers): every scene,
estimator and run in the JSON, the divergence rule, the table, the figure, --report."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def gen():
    spec = importlib.util.spec_from_file_location("generalize",
                                                  ROOT / "benchmarks" / "generalize.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["generalize"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_a_tiny_benchmark_writes_every_run(gen, tmp_path, capsys):
    out, fig = tmp_path / "g.json", tmp_path / "g.png"
    rc = gen.main(["--family", "sparse", "--scenes", "1", "--runs", "3", "--epochs", "6",
                   "--set", "estimator.kalman.process_noise=0.01",
                   "--set", "estimator.pf.particles=200", "--pf-particles", "400",
                   "--json", str(out), "--figure", str(fig)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "| sparse | map |" in text and "| all | pf |" in text
    data = json.loads(out.read_text())
    (scene,) = data["scenes"]
    assert scene["name"] == "sparse-100000" and scene["noise"] == "paper"
    assert set(scene["runs"]) == {"map", "kalman", "pf"}
    for rows in scene["runs"].values():
        assert [r["seed"] for r in rows] == [scene["seed"] + r for r in range(3)]
        assert {"target_rmse_m", "target_nees_mean", "target_nees_within_2sigma",
                "capture_epoch", "diverged", "cpu_ms_p50"} <= set(rows[0])
    assert scene["pcrb_m"] > 0 and scene["pcrb_by_estimator"]["kalman"] == scene["pcrb_m"]
    assert len(scene["pf_check"]["runs"]) == 2
    assert data["summary"]["sparse"]["map"]["runs"] == 3
    assert fig.stat().st_size > 10_000
    fig2 = tmp_path / "again.png"
    assert gen.main(["--report", str(out), "--figure", str(fig2)]) == 0
    assert "| sparse | kalman |" in capsys.readouterr().out and fig2.exists()


def test_divergence_rule(gen):
    """3x the scene's median run of the estimator, or 5x the scene's PCRB."""
    def rows(*rmse):
        return [{"target_rmse_m": e} for e in rmse]

    scene = {"pcrb_m": 0.1, "runs": {"map": rows(0.2, 0.25, 0.8), "pf": rows(0.3, 0.6, 0.3),
                                     "kalman": rows(0.3, None, 0.3)}}
    gen.mark_divergences(scene)
    assert [r["diverged"] for r in scene["runs"]["kalman"]] == [False, True, False]  # crashed
    assert [r["diverged"] for r in scene["runs"]["map"]] == [False, False, True]  # > 3 x 0.25
    assert [r["diverged"] for r in scene["runs"]["pf"]] == [False, True, False]  # > 5 x 0.1
