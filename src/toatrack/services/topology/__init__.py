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

The parts: `table` (roles, nodes, plan, processes, argv), `order` (wait-for and stop
order), `policy` (access control), `compose` (the compose files); every name is
re-exported here.
"""

from .compose import (
    COMPOSE_ROUTER,
    COMPOSE_RUN,
    COMPOSE_SCENARIO,
    COMPOSE_SECURE_DIR,
    COMPOSE_SECURE_ROUTER,
    compose_plan,
    compose_secure_yaml,
    compose_yaml,
    depends_on,
    main,
)
from .order import consumes_from, stop_groups, wait_default, wait_for
from .policy import access_policy, observer_node
from .table import (
    ACL_MESSAGES,
    ALWAYS,
    ANSWER_S,
    HANG_S,
    NEVER,
    OBSERVER,
    ON_FAILURE,
    PROJECT_IMAGE,
    RESTART_POLICIES,
    ROLES,
    ROUTER_IMAGE,
    Node,
    Process,
    ProcessSpec,
    Role,
    _node,
    _stages,
    anchor_group_args,
    module_command,
    nodes,
    plan,
    processes,
    service_argv,
)

__all__ = [
    "ACL_MESSAGES", "ALWAYS", "ANSWER_S", "COMPOSE_ROUTER", "COMPOSE_RUN", "COMPOSE_SCENARIO",
    "COMPOSE_SECURE_DIR", "COMPOSE_SECURE_ROUTER", "HANG_S", "NEVER", "OBSERVER", "ON_FAILURE",
    "PROJECT_IMAGE", "RESTART_POLICIES", "ROLES", "ROUTER_IMAGE", "Node", "Process",
    "ProcessSpec", "Role", "_node", "_stages", "access_policy", "anchor_group_args",
    "compose_plan", "compose_secure_yaml", "compose_yaml", "consumes_from", "depends_on",
    "main", "module_command", "nodes", "observer_node", "plan", "processes", "service_argv",
    "stop_groups", "wait_default", "wait_for",
]
