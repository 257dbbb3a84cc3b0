"""The Zenoh access-control policy of a `--secure` run, made from the node table: default
deny, each role allowed only its own keys, subjects by certificate common name."""

from __future__ import annotations

from collections.abc import Callable, Iterable

from ..state import adv_keys
from .table import ACL_MESSAGES, OBSERVER, Node, _node


def _adv_grants(n: Node, keys: Callable[[Iterable[str]], list[str]]
                ) -> list[tuple[str, list[str]]]:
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

    def keys(ks: Iterable[str]) -> list[str]:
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
