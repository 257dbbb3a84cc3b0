"""The distributed system's services, one subpackage each (design.md §1).

Each `services/<name>/__init__.py` holds the service's library objects (plain classes,
testable without Zenoh); `__main__.py` is a thin loop: flags, session, callbacks feeding a
queue, the main thread draining it with timeouts. `topology.py` is the one description of
which processes make a run, shared by the local runner and compose.yaml.
"""

from __future__ import annotations

import argparse
import sys

from .. import transport
from ..scenario import Scenario, ScenarioError, load_scenario

# the one list of services (cli.py dispatches `toatrack <service>` from it)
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


def load(args: argparse.Namespace) -> Scenario:
    """Logging, the runner's parent-death watch (as early as possible), and the scenario;
    a bad scenario ends the process with one line on stderr and status 2."""
    transport.adopt_parent()
    transport.setup_logging(args.log_level)
    try:
        return load_scenario(args.scenario, overrides=args.overrides)
    except ScenarioError as exc:
        print(f"toatrack {getattr(args, 'service', 'service')}: bad scenario: {exc}",
              file=sys.stderr)
        raise SystemExit(2) from None


def mobile_wait_list(sc: Scenario) -> list[str]:
    """Who a mobile waits for: its consumers, and every anchor, which must hear its
    emissions (peers relay nothing, design.md §4)."""
    return (["fusion/0", "navigator/0", "recorder/0"]
            + [f"anchor/{i}" for i in range(len(sc.anchors))])


def everyone(sc: Scenario) -> list[str]:
    """Every service/id of a run except the router and the target."""
    return (["recorder/0", "fusion/0", "navigator/0"]
            + [f"anchor/{i}" for i in range(len(sc.anchors))]
            + [f"mobile/{k}" for k in range(len(sc.mobiles))])
