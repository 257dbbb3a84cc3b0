"""Zenoh plumbing shared by every service: flags, session config, health, signals, clock.

Facts this code relies on (design.md §4, zenoh-python 1.10.2):
  * peers relay nothing for each other, so every service is a peer that listens on its own
    (loopback, ephemeral) endpoint, connects to the router and gossips: peers then mesh;
  * a put before the link is up is lost, so a service declares itself ready (liveliness
    token) only after the services it talks to answer its health query (`wait_for`);
  * a session with callback subscribers must be closed or the process hangs at exit;
  * a bare Event.wait() can miss SIGTERM: every loop here waits with a timeout.

The parts: `config` (session config and its flags), `process` (logging, parent death,
stalls, exit deadlines), `clock` (the epoch clock), `service` (one service's session,
health and lifecycle), `receive` (the checking subscriber callback). Everything is
re-exported here: `from toatrack import transport; transport.Service(...)`.
"""

from .clock import EpochClock
from .config import (
    CLIENT_CONNECT_TIMEOUT_MS,
    CONFIG_KEYS,
    DEFAULT_LEASE_MS,
    DEFAULT_LISTEN,
    DEFAULT_ROUTER,
    DEFAULT_SECURE_LISTEN,
    DEFAULT_SECURE_ROUTER,
    SECURE_CLIENT,
    SECURE_KEYS,
    SECURE_MODES,
    SECURE_PEER,
    TLS_KEYS,
    add_run_args,
    add_zenoh_args,
    config_values,
    secure_identity,
    zenoh_config,
)
from .process import (
    _LIBC,
    ALARM_AFTER_S,
    EXIT_DEADLINE_S,
    LOG_FORMAT,
    PARENT_PID_ENV,
    RECORDER_EXIT_DEADLINE_S,
    STACKS_SIGNAL,
    STALL_S,
    STALL_TICK_S,
    ParentWatch,
    StallWatch,
    adopt_parent,
    set_pdeathsig,
    setup_logging,
)
from .receive import MSGPACK_MIMES, payload_problem, receive
from .service import (
    NO_CONSOLIDATION,
    RELIABLE_CC,
    STOP_SETTLE_S,
    STOPPING,
    Service,
    wait_list,
)

__all__ = [
    "ALARM_AFTER_S", "CLIENT_CONNECT_TIMEOUT_MS", "CONFIG_KEYS", "DEFAULT_LEASE_MS",
    "DEFAULT_LISTEN", "DEFAULT_ROUTER", "DEFAULT_SECURE_LISTEN", "DEFAULT_SECURE_ROUTER",
    "EXIT_DEADLINE_S", "LOG_FORMAT", "MSGPACK_MIMES", "NO_CONSOLIDATION", "PARENT_PID_ENV",
    "RECORDER_EXIT_DEADLINE_S", "RELIABLE_CC", "SECURE_CLIENT", "SECURE_KEYS", "SECURE_MODES",
    "SECURE_PEER", "STACKS_SIGNAL", "STALL_S", "STALL_TICK_S", "STOPPING", "STOP_SETTLE_S",
    "TLS_KEYS", "_LIBC", "EpochClock", "ParentWatch", "Service", "StallWatch", "add_run_args",
    "add_zenoh_args", "adopt_parent", "config_values", "payload_problem", "receive",
    "secure_identity", "set_pdeathsig", "setup_logging", "wait_list", "zenoh_config",
]
