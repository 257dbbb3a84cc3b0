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
