"""A service's Zenoh session config and the flags that set it (the zenoh-python examples'
`-e/-l/-c/-m/--cfg`, plus --secure and the lease): what a flag, the config file and our
defaults each decide, in one place the CLI, the runner and every service share."""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import zenoh

from ..identity import Identity

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
DEFAULT_SECURE_ROUTER = "tls/127.0.0.1:7447"
DEFAULT_SECURE_LISTEN = "tls/127.0.0.1:0"
# Zenoh's own default: a link whose peer sent nothing for this long is closed. 3 s made a
# service frozen for 3 s (SIGSTOP) lose every link: on SIGCONT it saw every peer's token
# go (a fusion marked all 15 anchors lost). Hangs are the runner's to see (it asks every
# service's health, launch/liveness.py); a killed process's links close at once anyway.
DEFAULT_LEASE_MS = 10000
SECURE_CLIENT, SECURE_PEER = "client", "peer"
SECURE_MODES = (SECURE_CLIENT, SECURE_PEER)


# --------------------------------------------------------------------------- flags


def add_zenoh_args(p: argparse.ArgumentParser, *, router: bool = False) -> None:
    """The zenoh-python examples' flags, plus the run's identity."""
    p.add_argument("-e", "--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to connect to (default {DEFAULT_ROUTER}" +
                   (", none for the router)" if router else ")"))
    p.add_argument("-l", "--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on (default "
                   f"{DEFAULT_ROUTER if router else DEFAULT_LISTEN})")
    p.add_argument("-c", "--config", type=Path, default=None,
                   help="a Zenoh JSON5 config file: what it sets is kept, except what a "
                        "flag given here sets")
    if not router:
        p.add_argument("-m", "--mode", choices=("peer", "client"), default=None,
                       help="Zenoh session mode (default peer: peers mesh with each other; "
                            "a client links to the router only, which forwards its traffic: "
                            "what many light nodes on one host want, e.g. anchor groups)")
    p.add_argument("--secure", type=Path, default=None, metavar="DIR",
                   help="mutual TLS with DIR/ca.pem and this node's DIR/<role>-<id>.pem/.key "
                        "(python -m toatrack.security makes them); the router enforces "
                        "DIR/policy.json5; TLS endpoints (default "
                        f"{DEFAULT_SECURE_ROUTER})")
    p.add_argument("--secure-mode", choices=SECURE_MODES, default=SECURE_CLIENT,
                   help="with --secure: 'client' (default): every service a client of the "
                        "router, which enforces the policy; 'peer': peers that mesh, each "
                        "enforcing the policy itself")
    p.add_argument("--cfg", action="append", default=None, type=_cfg_pair, metavar="KEY:VALUE",
                   help="any Zenoh config change, as in the zenoh-python examples: KEY a "
                        "config path, VALUE JSON5, e.g. --cfg 'transport/unicast/max_links:2' "
                        "(repeatable; applied last, so it wins over the other flags)")
    p.add_argument("--lease-ms", type=int, default=None,
                   help=f"link lease: how fast a hung peer's liveliness token vanishes "
                        f"(default {DEFAULT_LEASE_MS})")
    p.add_argument("--log-level", default=os.environ.get("TOATRACK_LOG", "INFO"))


def add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="example1", help="bundled name or TOML path")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="FIELD=VALUE", help="scenario override (repeatable)")
    p.add_argument("--run-id", default="default", help="letters, digits and '-'")
    p.add_argument("--speed", type=float, default=1.0,
                   help="real-time factor: 5 = five times faster than real time")
    p.add_argument("--wait-for", default=None,
                   help="comma list of service/id to wait for before going ready "
                        "(default: the services this one talks to; '' = none)")
    p.add_argument("--wait-timeout", type=float, default=30.0)


# the keys zenoh_config sets (when neither a flag nor the config file does)
CONFIG_KEYS = ("mode", "connect/endpoints", "listen/endpoints", "connect/retry",
               "connect/timeout_ms", "scouting/multicast/enabled", "scouting/gossip/enabled",
               "transport/link/tx/lease")
CLIENT_CONNECT_TIMEOUT_MS = 30000  # a client's open waits this long for the router
# and with a secure identity
TLS_KEYS = ("root_ca_certificate", "enable_mtls", "listen_certificate", "listen_private_key",
            "connect_certificate", "connect_private_key", "verify_name_on_connect",
            "close_link_on_expiration")
SECURE_KEYS = (*(f"transport/link/tls/{k}" for k in TLS_KEYS), "transport/link/protocols",
               "access_control")


def secure_identity(directory: Path | str | None, service: str, ident: str | int
                    ) -> Identity | None:
    """The Identity (identity.py, security.Identity) of `service/ident` in a --secure
    directory (None: insecure)."""
    if directory is None:
        return None
    return Identity(Path(directory), f"{service}-{ident}")


def config_values(mode: str = "peer", connect: Iterable[str] | None = None,
                  listen: Iterable[str] | None = None, config_file: Path | None = None,
                  lease_ms: int | None = None, secure: Any = None,
                  secure_mode: str = SECURE_CLIENT) -> dict:
    """What zenoh_config inserts, {key: value}: a flag given (not None) always wins; a key
    the config file sets is kept (absent here); every other key gets our default (peer or
    the service's mode, own loopback listener, router connection, no multicast, gossip
    on, fast connect retries, short lease).

    With `secure` (a security.Identity): mutual TLS with its certificate on every link,
    TLS the only protocol, TLS endpoints; in `secure_mode` "client" a peer becomes a
    client of the router (peers would link to each other directly, past the router's
    policy) and only the router loads the access-control policy; in "peer" every node
    loads it, so each link is checked at whichever end receives.

    "The file sets a key" is read as "its value differs from zenoh's default", since
    zenoh-python parses the JSON5 and keeps no trace of what was written: a file that
    spells out a zenoh default (e.g. `connect: {endpoints: []}`) gets ours instead."""
    if secure_mode not in SECURE_MODES:
        raise ValueError(f"secure mode must be one of {SECURE_MODES}: {secure_mode!r}")
    from_file, file_mode = _set_by_file(config_file, secure is not None)
    if secure is not None and mode == "peer" and secure_mode == SECURE_CLIENT:
        mode = "client"
    eff_mode = file_mode or mode
    out: dict = {} if "mode" in from_file else {"mode": mode}
    out.update(_endpoints(eff_mode, connect, listen, from_file, secure is not None))
    defaults: dict[str, Any] = {
        "connect/retry": {"period_init_ms": 50, "period_max_ms": 1000,
                          "period_increase_factor": 2},
        "scouting/multicast/enabled": False, "scouting/gossip/enabled": True,
        "transport/link/tx/lease": DEFAULT_LEASE_MS}
    if eff_mode == "client":  # zenoh's client default (0) fails at once without a router
        defaults["connect/timeout_ms"] = CLIENT_CONNECT_TIMEOUT_MS
    out.update({k: v for k, v in defaults.items() if k not in from_file})
    if lease_ms is not None:
        out["transport/link/tx/lease"] = int(lease_ms)
    if secure is not None:
        out.update(_secure_values(secure, eff_mode, secure_mode, from_file))
    return out


def _set_by_file(config_file: Path | None, secure: bool) -> tuple[set[str], str | None]:
    """The keys of ours a config file sets (differs from zenoh's default), and its mode."""
    if config_file is None:
        return set(), None
    conf, base = zenoh.Config.from_file(str(config_file)), zenoh.Config()
    keys = CONFIG_KEYS + (SECURE_KEYS if secure else ())
    from_file = {k for k in keys if conf.get_json(k) != base.get_json(k)}
    mode = json.loads(conf.get_json("mode")) if "mode" in from_file else None
    return from_file, mode


def _endpoints(mode: str, connect: Iterable[str] | None, listen: Iterable[str] | None,
               from_file: set[str], secure: bool) -> dict:
    router_ep = DEFAULT_SECURE_ROUTER if secure else DEFAULT_ROUTER
    listen_ep = DEFAULT_SECURE_LISTEN if secure else DEFAULT_LISTEN
    out: dict = {}
    if connect is not None:
        out["connect/endpoints"] = list(connect)
    elif "connect/endpoints" not in from_file:
        out["connect/endpoints"] = [] if mode == "router" else [router_ep]
    if listen is not None:
        out["listen/endpoints"] = list(listen)
    elif "listen/endpoints" not in from_file and mode != "client":
        out["listen/endpoints"] = [router_ep if mode == "router" else listen_ep]
    return out


def _secure_values(secure: Any, mode: str, secure_mode: str, from_file: set[str]) -> dict:
    enforce = mode == "router" or (mode == "peer" and secure_mode == SECURE_PEER)
    secure.check(need_policy=enforce and "access_control" not in from_file)
    out = {f"transport/link/tls/{k}": v for k, v in secure.tls().items()
           if f"transport/link/tls/{k}" not in from_file}
    if "transport/link/protocols" not in from_file:
        out["transport/link/protocols"] = ["tls"]
    if enforce and "access_control" not in from_file:
        out["access_control"] = secure.load_policy()
    return out


def _cfg_pair(text: str) -> tuple[str, str]:
    """`--cfg KEY:VALUE` split at the first colon (VALUE is JSON5, checked by Zenoh)."""
    key, sep, value = text.partition(":")
    if not sep or not value:
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE, got {text!r}")
    return key, value


def zenoh_config(mode: str = "peer", connect: Iterable[str] | None = None,
                 listen: Iterable[str] | None = None, config_file: Path | None = None,
                 lease_ms: int | None = None, secure: Identity | None = None,
                 secure_mode: str = SECURE_CLIENT,
                 cfg: Iterable[tuple[str, str]] | None = None) -> zenoh.Config:
    """The session config: the file (if any) with `config_values` inserted, then the
    `--cfg` pairs (a bad one raises ValueError naming it)."""
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    for key, value in config_values(mode, connect, listen, config_file, lease_ms, secure,
                                    secure_mode).items():
        conf.insert_json5(key, json.dumps(value))
    for key, value in cfg or ():
        try:
            conf.insert_json5(key, value)
        except Exception as err:  # zenoh raises its own error type
            raise ValueError(f"--cfg {key}:{value}: {err}") from err
    return conf
