"""What the node table implies for start and stop: who publishes to whom (by Zenoh's key
algebra), whom each service waits for before it goes ready, and the runner's stop order."""

from __future__ import annotations

import zenoh

from ...scenario import Scenario
from .table import Node, nodes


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
