"""The node table: one declarative description of a run's participants, and everything
derived from it.

`ROLES` says, per role, which key expressions (under `toatrack/<run>/`, `{id}` the
instance) it publishes, subscribes to, queries and watches the liveliness of, which roles
must be up before it starts, and its restart policy. `nodes(sc)` expands it for a
scenario (one anchor node per anchor, one mobile node per mobile sensor). From that table
come:

  * `plan`: the processes the runner starts, with their start stage (the longest chain of
    `after` dependencies) and flags; `compose_yaml` writes the same list for compose;
    `processes` groups them into OS processes (one per node, or several anchors in one
    process for the local runner's `--anchors-per-process`);
  * `wait_for`: each service's default `--wait-for` (who must answer its health query
    before it goes ready: design.md §4, a put before the link is up is lost);
  * `stop_groups`: the order the runner stops processes in;
  * `access_policy`: the Zenoh access-control policy of `--secure` (default deny; each
    role may put only on its own keys; subjects by certificate common name).

compose.yaml is generated (`python -m toatrack.services.topology > compose.yaml`), and
so is the secure override (`... topology --secure > compose.secure.yaml`); a test checks
both committed files are up to date.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, replace

import zenoh

from ..scenario import Scenario, load_scenario
from ..transport import RECORDER_EXIT_DEADLINE_S
from .state import STORE_KEYS, adv_keys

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


ProcessSpec = Node  # the runner's name for a node it starts


def _node(service: str, ident: int | str, args=()) -> Node:
    r = ROLES[service]
    i = str(ident)

    def fill(keys):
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

    def stage(role: str, seen=()) -> int:
        if role in seen:
            raise ValueError(f"start dependencies loop through {role}")
        if role not in out:
            deps = ROLES[role].after
            out[role] = 0 if not deps else 1 + max(stage(d, (*seen, role)) for d in deps)
        return out[role]

    for role in ROLES:
        stage(role)
    return out


def nodes(sc: Scenario, *, fusion_args=(), anchor_args=(), target_args=(),
          recorder_args=(), mobile_args=(), navigator_args=(),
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


def plan(sc: Scenario, **kw) -> list[Node]:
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


# --------------------------------------------------------------------------- derived


def _intersects(a: str, b: str) -> bool:
    """Whether two key expressions can match a common key (Zenoh's own algebra)."""
    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def consumes_from(consumer: Node, producer: Node) -> bool:
    """Whether `consumer` subscribes to something `producer` publishes."""
    return any(_intersects(s, p) for s in consumer.subscribes for p in producer.publishes)


def wait_for(table: list[Node], node: Node) -> list[str]:
    """service/id list a node waits for before going ready (its `--wait-for` default).

    The clock waits for every other service. Any other node waits for the consumers of
    what it publishes that start no later than itself (so its first puts are not lost),
    and for the producers of what it consumes that started before it (so their first
    puts to it are not lost either); never for a node of a later stage, which waits for
    it instead, nor for the router (its session is connected before anything else)."""
    procs = [n for n in table if n.process and n.name != node.name and not n.relays]
    if node.clock:
        return [n.health for n in procs]
    out = []
    for n in procs:
        if n.stage <= node.stage and consumes_from(n, node):
            out.append(n.health)
        elif n.stage < node.stage and consumes_from(node, n):
            out.append(n.health)
    return out


def wait_default(sc: Scenario, service: str, ident: str | int = "0") -> list[str]:
    """`wait_for` of one service of a scenario's run."""
    table = nodes(sc)
    mine = [n for n in table if n.service == service]
    if not mine:
        raise ValueError(f"no {service!r} in the node table")
    # an instance the table does not list (e.g. `fusion --id 1` by hand) waits like the
    # role's first one
    me = next((n for n in mine if n.ident == str(ident)), mine[0])
    return [h for h in wait_for(table, me) if h != f"{service}/{ident}"]


def stop_groups(table: list[Node]) -> list[list[Node]]:
    """The order the runner stops processes in: the reverse of the start stages, where
    the producers go together, then each node that must outlive them alone (the one
    subscribed to every key, which drains and writes the recording), the router last."""
    procs = sorted((n for n in table if n.process), key=lambda n: -n.stage)
    sinks = [n for n in procs if "**" in n.subscribes]
    routers = [n for n in procs if n.relays]
    producers = [n for n in procs if n not in sinks and n not in routers]
    return [g for g in [producers, *[[s] for s in sinks], routers] if g]


def _adv_grants(n: Node, keys) -> list[tuple[str, list[str]]]:
    """What zenoh.ext's caches need (services/state.py), on the `@adv` keys of a node's
    own data only: a publisher's cache queryable, its replies (samples on its own keys) and
    its liveliness token; a subscriber's history queries and its watch of the publishers'
    tokens on what it consumes (and what it queries, a restart's fetch)."""
    mine = [adv_keys(k) for k in keys(n.publishes)]
    wanted = [adv_keys(k) for k in keys([*n.subscribes, *n.queries])
              if not k.endswith("/health/**")]
    watched = [adv_keys(k) for k in keys(n.subscribes)]
    return [("declare_queryable", mine), ("reply", [*keys(n.publishes), *mine]),
            ("liveliness_token", mine), ("query", wanted),
            ("declare_liveliness_subscriber", watched), ("liveliness_query", watched)]


def observer_node() -> Node:
    """The observer's node (CN observer-0): in every policy, in no table."""
    return _node(OBSERVER, 0)


def access_policy(table: list[Node], run: str, *, peers: bool = False,
                  observer: bool = True) -> dict:
    """The Zenoh `access_control` section for a run (zenoh 1.x schema).

    Default deny. Every node is a subject by its certificate's common name. Ingress (what
    a node may send): put on its own keys, declare subscribers on what it consumes,
    query what it queries, and (a service) a health queryable, its replies and a
    liveliness token on its own health key. Egress (what may be sent to it) is open under
    the run prefix for every known subject: it only ever receives what its own (checked)
    subscriptions, queries and queryables ask for. With `peers` (every service a peer
    enforcing this same policy), the router is a subject too and may forward anything
    under the prefix, since what it forwards passed its own ingress check first. With
    `observer`, the read-only observer subject (ROLES["observer"]) is in it too."""
    pre = f"toatrack/{run}"

    def keys(ks):
        return [f"{pre}/{k}" for k in ks]

    rules = [{"id": "egress", "permission": "allow", "flows": ["egress"],
              "messages": list(ACL_MESSAGES),
              "key_exprs": [f"{pre}/**", adv_keys(f"{pre}/**")]}]
    subjects, policies = [], []
    members = [n for n in table if peers or not n.relays]
    if observer and not any(n.service == OBSERVER for n in members):
        members.append(observer_node())  # so that an observer issued later is covered
    for n in members:
        subjects.append({"id": n.common_name, "cert_common_names": [n.common_name]})
        grants = [("put", keys(n.publishes)),
                  ("declare_subscriber", keys(n.subscribes)),
                  ("query", keys(n.queries)),
                  ("declare_liveliness_subscriber", keys(n.liveliness_subscribes)),
                  ("liveliness_query", keys(n.liveliness_queries))]
        if n.process:  # a service answers health queries and holds a liveliness token,
            # and a second one, "<health key>/stopping", as it leaves on purpose
            grants += [("declare_queryable", keys([n.health_key, *n.serves])),
                       ("reply", keys([n.health_key, *n.serves])),
                       ("liveliness_token", keys([n.health_key, f"{n.health_key}/stopping"]))]
        grants += [(f"{m}@adv", ks) for m, ks in _adv_grants(n, keys)]
        if n.relays:  # forwards what its own ingress let through
            grants = [(m, [f"{pre}/**", adv_keys(f"{pre}/**")]) for m in ACL_MESSAGES]
        ids = []
        for message, ks in grants:
            if not ks:
                continue
            rid = f"{n.common_name}:{message}"
            message = message.removesuffix("@adv")
            rules.append({"id": rid, "permission": "allow", "flows": ["ingress"],
                          "messages": [message], "key_exprs": ks})
            ids.append(rid)
        policies.append({"id": n.common_name, "rules": ["egress", *ids],
                         "subjects": [n.common_name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# --------------------------------------------------------------------------- argv


def service_argv(p: Node, *, scenario: str, run_id: str, speed: str, router: str,
                 overrides=(), secure: str | None = None, secure_mode: str | None = None
                 ) -> list[str]:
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


# --------------------------------------------------------------------------- compose

COMPOSE_SCENARIO = "example1"
COMPOSE_ROUTER = "tcp/127.0.0.1:7447"
COMPOSE_SECURE_ROUTER = "tls/127.0.0.1:7447"
COMPOSE_SECURE_DIR = "/secure"  # where compose.secure.yaml mounts ./secure
COMPOSE_RUN = "${RUN_ID:-compose}"


def compose_plan() -> list[Node]:
    from ..estimators import default_name

    return plan(load_scenario(COMPOSE_SCENARIO),
                recorder_args=("--out", "/runs"),
                fusion_args=("--estimator", "${ESTIMATOR:-" + default_name() + "}"),
                target_args=("--epochs", "${EPOCHS:-100}"))


def _q(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _flow(items) -> str:
    return "[" + ", ".join(_q(a) for a in items) + "]"


def depends_on(table: list[Node], node: Node) -> list[str]:
    """compose's depends_on: every node of the roles it starts after, and the router."""
    return sorted({q.name for q in table if q.process and q.name != node.name
                   and (q.service in node.after or (q.relays and not node.relays))})


def compose_yaml() -> str:
    """compose.yaml for Example 1: the router is the official Zenoh image, every other
    process runs this project's image. Host networking keeps every endpoint on loopback,
    as on the local runner (set RUN_ID, SPEED, ESTIMATOR, EPOCHS in the environment)."""
    lines = [
        "# Generated by `python -m toatrack.services.topology > compose.yaml`: do not edit.",
        "# The same process list as `toatrack launch` (src/toatrack/services/topology.py);",
        "# tests/integration/test_compose.py checks this file is up to date.",
        "# Example 1. Host networking: every endpoint stays on 127.0.0.1.",
        "# Usage:",
        "#   mkdir -p runs    # before the first run: a missing ./runs is created root-owned",
        "#   export UID GID=$(id -g)    # the services run as you, so they can write ./runs",
        "#   docker compose build",
        "#   RUN_ID=demo SPEED=5 EPOCHS=100 docker compose up --abort-on-container-exit \\",
        "#       --exit-code-from target",
        "# The target exits after its last epoch (a moment later, so the last estimate is",
        "# recorded): --abort-on-container-exit then stops the run (the recorder writes",
        "# runs/$RUN_ID/summary.json and the .rrd on SIGTERM), and --exit-code-from target",
        "# gives its status: 0 when every epoch was emitted.",
        "# Secure (mutual TLS, per-role access control): see compose.secure.yaml.",
        "name: toatrack",
        "x-toatrack: &toatrack",
        f"  image: {PROJECT_IMAGE}",
        "  build:",
        "    context: .",
        "    dockerfile: docker/Dockerfile",
        "  user: \"${UID:-1000}:${GID:-1000}\"",
        "  network_mode: host",
        "  init: true",
        "  restart: \"no\"",
        "services:",
    ]
    speed = "${SPEED:-1}"
    table = compose_plan()
    for p in table:
        argv = service_argv(p, scenario=COMPOSE_SCENARIO, run_id=COMPOSE_RUN, speed=speed,
                            router=COMPOSE_ROUTER)
        lines.append(f"  {p.name}:")
        if p.service == "router":
            lines += [f"    image: {ROUTER_IMAGE}", "    network_mode: host", "    init: true",
                      "    command: " + _flow([*argv[:2], "--no-multicast-scouting"])]
            continue
        lines.append("    <<: *toatrack")
        lines.append("    command: " + _flow([*module_command(p), *argv]))
        if p.service == "recorder":
            # compose's default 10 s before SIGKILL is shorter than the recorder's close
            grace = int(RECORDER_EXIT_DEADLINE_S + 1)
            lines += ["    volumes:", "      - ./runs:/runs", f"    stop_grace_period: {grace}s"]
        lines.append("    depends_on: [" + ", ".join(depends_on(table, p)) + "]")
    return "\n".join(lines) + "\n"


def compose_secure_yaml() -> str:
    """compose.secure.yaml, an override of compose.yaml: every service with its own
    certificate and key (and nothing else's), TLS endpoints, and the router image run with
    the generated zenohd config (mutual TLS, the access-control policy)."""
    d = COMPOSE_SECURE_DIR
    lines = [
        "# Generated by `python -m toatrack.services.topology --secure > compose.secure.yaml`:",
        "# do not edit. Runs compose.yaml with mutual TLS and per-role access control.",
        "# Usage (the policy names the run id, so generate for the RUN_ID you will use):",
        "#   python -m toatrack.security ./secure --scenario example1 --run-id demo \\",
        f"#       --root {d} --router-listen {COMPOSE_SECURE_ROUTER}",
        "#   RUN_ID=demo SPEED=5 EPOCHS=100 docker compose -f compose.yaml \\",
        "#       -f compose.secure.yaml up --abort-on-container-exit --exit-code-from target",
        "# Each container mounts the CA, its own certificate and its own private key only;",
        "# the router mounts the generated zenohd config (router.json5) as well.",
        "services:",
    ]
    speed = "${SPEED:-1}"
    for p in compose_plan():
        cn = p.common_name
        mounts = [f"./secure/ca.pem:{d}/ca.pem:ro", f"./secure/{cn}.pem:{d}/{cn}.pem:ro",
                  f"./secure/{cn}.key:{d}/{cn}.key:ro"]
        lines.append(f"  {p.name}:")
        if p.service == "router":
            mounts.append(f"./secure/router.json5:{d}/router.json5:ro")
            lines.append("    command: " + _flow(["-c", f"{d}/router.json5"]))
            lines.append("    user: \"${UID:-1000}:${GID:-1000}\"  # reads the 0600 key")
        else:
            argv = service_argv(p, scenario=COMPOSE_SCENARIO, run_id=COMPOSE_RUN,
                                speed=speed, router=COMPOSE_SECURE_ROUTER, secure=d)
            lines.append("    command: " + _flow([*module_command(p), *argv]))
        if p.service == "recorder":
            mounts.insert(0, "./runs:/runs")
        lines += ["    volumes:", *[f"      - {m}" for m in mounts]]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m toatrack.services.topology",
                                description="print compose.yaml (or its secure override)")
    p.add_argument("--secure", action="store_true", help="print compose.secure.yaml")
    args = p.parse_args(argv)
    sys.stdout.write(compose_secure_yaml() if args.secure else compose_yaml())
    return 0


if __name__ == "__main__":
    sys.exit(main())
