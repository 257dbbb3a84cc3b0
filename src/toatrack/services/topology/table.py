"""The node table itself: each role's keys, start dependencies and restart policy
(`ROLES`), a scenario's nodes and the runner's plan of them, their grouping into OS
processes, and the flags each is started with (the same for the runner and compose)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

from ...scenario import Scenario
from ..state import STORE_KEYS

ROUTER_IMAGE = "eclipse/zenoh:1.10.2"
PROJECT_IMAGE = "toatrack:latest"

# restart policies: what the runner does when a process dies mid-run (launch.Runner.supervise):
# "always" restarts it whatever its exit status, "on-failure" unless it exited 0, "never"
# leaves it down (the run is then incomplete if it was the clock)
ALWAYS, ON_FAILURE, NEVER = "always", "on-failure", "never"
RESTART_POLICIES = (ALWAYS, ON_FAILURE, NEVER)

# liveness deadline: the longest time between two answers of a service in normal runs was
# 0.3-0.6 s at load 18-33 on two cores (launch.json "liveness")
ANSWER_S = 1.5
# a service silent this long is killed and restarted: a fusion frozen 3 s is silent 4.5 s
# while it catches up (killed at 6 s it lost the run); the links' lease is as long
# (transport.DEFAULT_LEASE_MS), so a service silent longer is lost to its peers anyway
HANG_S = 10.0

# every message type Zenoh's access control filters (zenoh 1.x names)
OBSERVER = "observer"  # the read-only role (ROLES, access_policy)
ACL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable",
                "reply", "liveliness_token", "declare_liveliness_subscriber",
                "liveliness_query")


@dataclass(frozen=True)
class Role:
    """What one kind of participant does on the wire (keys relative to the run prefix)."""

    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    queries: tuple[str, ...] = ("health/**",)  # Service.wait_for, Service.run_epoch
    liveliness_subscribes: tuple[str, ...] = ()
    liveliness_queries: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()  # queryables besides its health (the run's store)
    # roles whose every node goes ready before this one does (each service waits for its
    # own peers: `wait_for`); the runner spawns every process at once, this orders readiness
    after: tuple[str, ...] = ()
    restart: str = ON_FAILURE
    process: bool = True  # False: a participant that is not a service (the runner)
    clock: bool = False  # waits for every other node before going ready (the target)
    relays: bool = False  # routes others' traffic (the router)
    # liveness (launch.Runner): a service that has not answered its health query for
    # `answer_s` is reported (frozen or hung); after `hang_s` it is killed and restarted per
    # its restart policy (None: never killed, only reported). Waiting first, because a
    # restart costs ~1-2 s of downtime and its own catch-up: a merely slow service that
    # comes back is better waited for, one that does not is restarted.
    answer_s: float = ANSWER_S
    hang_s: float | None = HANG_S


ROLES: dict[str, Role] = {
    "router": Role(queries=(), relays=True),
    # the recorder also keeps the run's recent state that no publisher's cache outlives
    # (services/state.py): it answers gets on the keys of what it keeps
    # a restarted recorder starts a new segment and takes what came meanwhile from the
    # publishers' caches, but its restart costs seconds: waited for longer (its own stall
    # detection names the epochs at risk)
    "recorder": Role(subscribes=("**",), liveliness_subscribes=("health/**",),
                     serves=STORE_KEYS, after=("router",), hang_s=20.0),
    # fusion alone publishes its track state (what a restarted fusion resumes from); a
    # restarted fusion fetches its last track state and estimate from the run's store, the
    # samples and commands it missed from the publishers' caches (services/state.py)
    "fusion": Role(publishes=("estimate/**", "state/fusion/**"), subscribes=("toa/**", "cmd/**"),
                   queries=("health/**", "estimate/**", "cmd/**", "toa/**", "state/**"),
                   liveliness_subscribes=("health/anchor/**",), after=("recorder",)),
    "navigator": Role(publishes=("cmd/**",), subscribes=("estimate/**",),
                      after=("fusion",)),
    "anchor": Role(publishes=("toa/anchor/{id}/**",), subscribes=("truth/**",),
                   after=("navigator",)),
    "mobile": Role(publishes=("truth/mobile/{id}", "toa/mobile/{id}/**"),
                   subscribes=("cmd/mobile/{id}", "truth/target/**"),
                   queries=("health/**", "truth/mobile/{id}"), after=("navigator",)),
    # the world's clock: restarting it would emit the run's epochs a second time
    "target": Role(publishes=("truth/target/**",), after=("anchor", "mobile"), restart=NEVER,
                   clock=True, hang_s=None),
    # `toatrack launch` itself: watches estimates (progress, exit rule), the truth (the live
    # position error and range), and liveliness (a service lost mid-run)
    "launch": Role(subscribes=("estimate/**", "truth/**"), liveliness_queries=("health/**",),
                   liveliness_subscribes=("health/**",), process=False),
    # a user's own read-only subscriber (a dashboard, a bridge): estimates, commands and
    # health, nothing published. Its certificates (`toatrack cert observer`) all carry the CN
    # observer-0, the subject every policy names: one issued after the router started is
    # covered (Zenoh's policy cannot change at run time). Not in `nodes()`: no process, and
    # no certificate unless one is asked for.
    OBSERVER: Role(subscribes=("estimate/**", "cmd/**"), liveliness_queries=("health/**",),
                   liveliness_subscribes=("health/**",), process=False),
}


@dataclass(frozen=True)
class Node:
    """One participant of a run: a service process, or the runner (process=False)."""

    name: str  # process / compose service name, and the log-line prefix: "anchor-3"
    service: str  # its role, and the module toatrack.services.<service>
    ident: str  # "3" (health key toatrack/<run>/health/<service>/<ident>)
    stage: int = 0  # start stage: 1 + the latest stage among the roles it starts after
    args: tuple[str, ...] = ()  # service-specific flags
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    liveliness_subscribes: tuple[str, ...] = ()
    liveliness_queries: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    after: tuple[str, ...] = ()
    restart: str = ON_FAILURE
    process: bool = True
    clock: bool = False
    relays: bool = False
    answer_s: float = ANSWER_S
    hang_s: float | None = HANG_S

    @property
    def health(self) -> str:
        """service/id, as in wait lists and health replies."""
        return f"{self.service}/{self.ident}"

    @property
    def health_key(self) -> str:
        """Its liveliness token and health queryable, relative to the run prefix."""
        return f"health/{self.service}/{self.ident}"

    @property
    def common_name(self) -> str:
        """The CN of its certificate under --secure: role and id, "anchor-3"."""
        return f"{self.service}-{self.ident}"


Args = Iterable[str]  # a service's extra flags

ProcessSpec = Node  # the runner's name for a node it starts


def _node(service: str, ident: int | str, args: Iterable[str] = ()) -> Node:
    r = ROLES[service]
    i = str(ident)

    def fill(keys: Iterable[str]) -> tuple[str, ...]:
        return tuple(k.replace("{id}", i) for k in keys)

    name = f"{service}-{i}" if service in ("anchor", "mobile") else service
    return Node(name, service, i, args=tuple(args), publishes=fill(r.publishes),
                subscribes=fill(r.subscribes), queries=fill(r.queries),
                liveliness_subscribes=fill(r.liveliness_subscribes),
                liveliness_queries=fill(r.liveliness_queries), serves=fill(r.serves),
                after=r.after, restart=r.restart, process=r.process, clock=r.clock,
                relays=r.relays, answer_s=r.answer_s, hang_s=r.hang_s)


def _stages() -> dict[str, int]:
    """Role -> start stage: 0 without dependencies, else 1 + the latest one it waits on."""
    out: dict[str, int] = {}

    def stage(role: str, seen: tuple[str, ...] = ()) -> int:
        if role in seen:
            raise ValueError(f"start dependencies loop through {role}")
        if role not in out:
            deps = ROLES[role].after
            out[role] = 0 if not deps else 1 + max(stage(d, (*seen, role)) for d in deps)
        return out[role]

    for role in ROLES:
        stage(role)
    return out


def nodes(sc: Scenario, *, fusion_args: Args = (), anchor_args: Args = (),
          target_args: Args = (), recorder_args: Args = (), mobile_args: Args = (),
          navigator_args: Args = (),
          include_runner: bool = False) -> list[Node]:
    """The run's node table for a scenario, in start order."""
    st = _stages()
    table = [_node("router", 0), _node("recorder", 0, recorder_args),
             _node("fusion", 0, fusion_args), _node("navigator", 0, navigator_args)]
    table += [_node("anchor", i, ("--id", str(i), *anchor_args))
              for i in range(len(sc.anchors))]
    table += [_node("mobile", k, ("--id", str(k), *mobile_args))
              for k in range(len(sc.mobiles))]
    table.append(_node("target", 0, target_args))
    if include_runner:
        table.append(_node("launch", 0))
    return sorted((replace(n, stage=st[n.service]) for n in table),
                  key=lambda n: n.stage)  # stable: the order above within a stage


def plan(sc: Scenario, **kw: Any) -> list[Node]:
    """The processes a run starts (every node but the runner), in start order."""
    return [n for n in nodes(sc, **kw) if n.process]


@dataclass(frozen=True)
class Process:
    """One OS process of a run: `node` says how it is started (name, service, flags,
    stage, restart policy), `members` which nodes of the table it hosts (one, or several
    anchors, each with its own session, identity and health key)."""

    node: Node
    members: tuple[Node, ...]

    @property
    def name(self) -> str:
        return self.node.name


def anchor_group_args(members: tuple[Node, ...]) -> tuple[str, ...]:
    """The anchor service's flags for several anchors in one process: `--ids A-B` (a
    contiguous range), or `--id I` for a group of one. A group's anchors are Zenoh clients
    of the router (`-m client`): peers mesh with every other peer (gossip), so N anchor
    peers would add ~N^2/2 links, and a client links to the router only."""
    ids = [int(n.ident) for n in members]
    if len(ids) == 1:
        return ("--id", str(ids[0]))
    if ids != list(range(ids[0], ids[-1] + 1)):
        raise ValueError(f"an anchor group must be a contiguous range of ids: {ids}")
    return ("-m", "client", "--ids", f"{ids[0]}-{ids[-1]}")


def processes(table: list[Node], anchors_per_process: int = 1) -> list[Process]:
    """The OS processes that host a table's service nodes, in start order: one per node,
    except that anchors go `anchors_per_process` to a process (named `anchors-A-B`; the
    flags after the anchor's `--id I` are kept). compose keeps one process per anchor."""
    if anchors_per_process < 1:
        raise ValueError(f"anchors per process must be >= 1: {anchors_per_process}")
    procs = [n for n in table if n.process]
    out: list[Process] = []
    anchors = [n for n in procs if n.service == "anchor"]
    groups = [tuple(anchors[i:i + anchors_per_process])
              for i in range(0, len(anchors), anchors_per_process)]
    placed = False
    for n in procs:
        if n.service != "anchor" or anchors_per_process == 1:
            out.append(Process(n, (n,)))
            continue
        if placed:
            continue
        placed = True
        for g in groups:
            first = g[0]
            rest = first.args[2:] if first.args[:2] == ("--id", first.ident) else first.args
            name = first.name if len(g) == 1 else f"anchors-{g[0].ident}-{g[-1].ident}"
            ident = first.ident if len(g) == 1 else f"{g[0].ident}-{g[-1].ident}"
            out.append(Process(replace(first, name=name, ident=ident,
                                       args=(*anchor_group_args(g), *rest)), g))
    return out



# --------------------------------------------------------------------------- argv


def service_argv(p: Node, *, scenario: str, run_id: str, speed: str, router: str,
                 overrides: Iterable[str] = (), secure: str | None = None,
                 secure_mode: str | None = None) -> list[str]:
    """The flags a process is started with (the same for the runner and compose)."""
    sec = [] if secure is None else ["--secure", secure]
    if secure is not None and secure_mode is not None:
        sec += ["--secure-mode", secure_mode]
    if p.service == "router":
        return ["-l", router, "--run-id", run_id, *sec]
    common = ["-e", router, "--scenario", scenario, "--run-id", run_id, "--speed", speed]
    for o in overrides:
        common += ["--set", o]
    return [*common, *sec, *p.args]


def module_command(p: Node, python: str = "python") -> list[str]:
    """`-P`: the working directory is not on the child's sys.path, so a stray `token.py`
    (or any module named like one the service imports) there cannot shadow the library."""
    return [python, "-P", "-m", f"toatrack.services.{p.service}"]
