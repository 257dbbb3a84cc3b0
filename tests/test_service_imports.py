"""What a service process imports to start (issue 17: an anchor imports no estimator,
scipy or Clarabel). Import lists, not wall time: each case runs in a fresh interpreter
the way the runner starts a service (`python -P`), up to its scenario load."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

HEAVY = ("clarabel", "scipy.stats", "scipy.optimize", "toatrack.estimators.kalman",
         "toatrack.estimators.map", "rerun", "matplotlib", "cryptography")

PROBE = """
import json, sys
from toatrack.services.{service} import __main__ as m
from toatrack.services import load
args = m.build_parser().parse_args(["--scenario", "example1", "--run-id", "t"{extra}])
load(args)
print(json.dumps(sorted(sys.modules)))
"""


def _modules(service: str, extra: str = "") -> set[str]:
    out = subprocess.run([sys.executable, "-P", "-c", PROBE.format(service=service,
                                                                    extra=extra)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout.splitlines()[-1]))


@pytest.mark.parametrize("service, extra", [("anchor", ', "--id", "0"'), ("target", ""),
                                            ("navigator", "")])
def test_a_service_that_runs_no_estimator_imports_none(service, extra):
    mods = _modules(service, extra)
    assert not {m for m in HEAVY if m in mods}, sorted(m for m in HEAVY if m in mods)


FUSION = """
import json, sys
from toatrack.services.fusion import __main__ as m
from toatrack.services import load
args = m.build_parser().parse_args(["--scenario", "example1", "--run-id", "t"])
m.build_core(load(args, estimators=True), args.estimator)
print(json.dumps(sorted(sys.modules)))
"""


def test_fusion_with_the_default_tracker_starts_without_scipy_stats():
    # scipy.stats alone costs ~0.7 s of import: a restarted fusion is down that much longer
    out = subprocess.run([sys.executable, "-P", "-c", FUSION], capture_output=True,
                         text=True, timeout=180)
    assert out.returncode == 0, out.stderr
    mods = set(json.loads(out.stdout.splitlines()[-1]))
    assert "toatrack.estimators.map" in mods and "scipy.stats" not in mods
