"""The distributed system's services, one subpackage each (design.md §1).

Each `services/<name>/__init__.py` holds the service's library objects (plain classes,
testable without Zenoh); `__main__.py` is a thin loop: flags, session, and callbacks that
either do the work themselves (the mobile) or hand it to the main thread, which blocks
until there is something to do (a sample due, an epoch complete or at its deadline, a
stop). `topology.py` is the one description of which processes make a run, shared by the
local runner and compose.yaml; `state.py` is the run's recent state that services
restarted mid-run resume from.
"""

from __future__ import annotations

import argparse
import sys

from .. import transport
from ..scenario import Scenario, ScenarioError, load_scenario

# the services; cli.py keeps a copy so that `toatrack simulate` never imports zenoh, and
# tests/test_simulator.py holds the two equal
SERVICES = ("router", "target", "anchor", "mobile", "fusion", "navigator", "recorder")


def base_parser(service: str, description: str, *, ident: bool = True) -> argparse.ArgumentParser:
    """Flags every service shares: Zenoh endpoints, scenario, run id, real-time factor."""
    p = argparse.ArgumentParser(prog=f"toatrack {service}", description=description)
    transport.add_zenoh_args(p)
    transport.add_run_args(p)
    if ident:
        p.add_argument("--id", default="0", help="this instance's index")
    p.set_defaults(service=service)
    return p


def load(args: argparse.Namespace, *, estimators: bool = False) -> Scenario:
    """Logging, the runner's parent-death watch (as early as possible), the --secure
    material, and the scenario; a bad scenario or missing key material ends the process
    with one line on stderr and status 2. Only a service that runs an estimator (fusion)
    asks for the [estimator] table (`estimators`): resolving it imports every estimator."""
    transport.adopt_parent()
    transport.setup_logging(args.log_level)
    check_secure(args)
    try:
        return load_scenario(args.scenario, overrides=args.overrides, estimators=estimators)
    except ScenarioError as exc:
        print(f"toatrack {getattr(args, 'service', 'service')}: bad scenario: {exc}",
              file=sys.stderr)
        raise SystemExit(2) from None


def check_secure(args: argparse.Namespace, service: str | None = None,
                 ident: str | None = None) -> None:
    """With --secure, the node's certificate, key and CA (and the policy, where it
    enforces it) must be there: else one line on stderr and status 2."""
    service = service or getattr(args, "service", "service")
    ident = ident if ident is not None else getattr(args, "id", "0")
    who = transport.secure_identity(getattr(args, "secure", None), service, ident)
    if who is None:
        return
    from ..security import SecurityError  # lazy: cryptography only for --secure

    enforces = service == "router" or getattr(args, "secure_mode", None) == transport.SECURE_PEER
    try:
        who.check(need_policy=enforces and getattr(args, "config", None) is None)
    except SecurityError as exc:
        print(f"toatrack {service}: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def default_wait(sc: Scenario, service: str, ident: str | int = "0") -> list[str]:
    """Who a service waits for before going ready (the node table's `wait_for`): the
    consumers of what it publishes and the earlier producers of what it consumes; the
    target waits for everyone."""
    from .topology import wait_default

    return wait_default(sc, service, ident)
