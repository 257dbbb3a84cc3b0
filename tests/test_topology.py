"""The node table and what is derived from it: stages, wait lists, stop order, compose's
depends_on, and the access policy's coverage of every key the services really use."""

from __future__ import annotations

import pytest
import zenoh

from toatrack import messages
from toatrack.scenario import load_scenario
from toatrack.services import state, topology

RUN = "topo"


@pytest.fixture(scope="module")
def sc():
    return load_scenario("example1")


@pytest.fixture(scope="module")
def table(sc):
    return topology.nodes(sc, include_runner=True)


def by_name(table):
    return {n.name: n for n in table}


def test_table_lists_every_participant_once(sc, table):
    names = [n.name for n in table]
    assert len(names) == len(set(names))
    assert [n.name for n in table if not n.process] == ["launch"]
    assert sum(n.service == "anchor" for n in table) == len(sc.anchors) == 15
    assert sum(n.service == "mobile" for n in table) == len(sc.mobiles) == 1
    assert {n.common_name for n in table} >= {"anchor-3", "mobile-0", "router-0", "fusion-0"}
    assert [n.name for n in topology.plan(sc)] == [n.name for n in table if n.process]


def test_stages_follow_the_start_dependencies(table):
    n = by_name(table)
    order = ["router", "recorder", "fusion", "navigator", "anchor-0", "target"]
    assert [n[x].stage for x in order] == sorted(n[x].stage for x in order)
    assert len({n[x].stage for x in order}) == len(order)
    assert n["anchor-7"].stage == n["mobile-0"].stage  # sensors start together
    for node in table:
        for dep in node.after:
            assert all(d.stage < node.stage for d in table if d.service == dep)
    assert [x.stage for x in table] == sorted(x.stage for x in table)  # start order


def test_wait_lists_are_the_consumers_and_earlier_producers(sc, table):
    anchors = {f"anchor/{i}" for i in range(15)}
    assert set(topology.wait_default(sc, "recorder")) == set()
    assert set(topology.wait_default(sc, "fusion")) == {"recorder/0"}
    assert set(topology.wait_default(sc, "navigator")) == {"recorder/0", "fusion/0"}
    assert set(topology.wait_default(sc, "anchor", 4)) == {"recorder/0", "fusion/0"}
    # anchors must hear the mobile's emissions: peers relay nothing (design.md §4)
    assert set(topology.wait_default(sc, "mobile", 0)) == (
        {"recorder/0", "fusion/0", "navigator/0"} | anchors)
    assert set(topology.wait_default(sc, "target")) == (
        {"recorder/0", "fusion/0", "navigator/0", "mobile/0"} | anchors)
    # an instance the table does not know waits like its role
    assert topology.wait_default(sc, "fusion", 1) == topology.wait_default(sc, "fusion")


def test_waits_never_deadlock_or_wait_for_a_later_stage(table):
    n = {x.health: x for x in table if x.process}
    for node in table:
        if not node.process:
            continue
        for w in topology.wait_for(table, node):
            assert n[w].stage <= node.stage, (node.name, w)
            if n[w].stage == node.stage:  # started together: must not wait back
                assert node.health not in topology.wait_for(table, n[w]), (node.name, w)


def test_stop_groups_reverse_the_start_and_keep_the_recorder_and_router_last(table):
    groups = topology.stop_groups(table)
    flat = [x.name for g in groups for x in g]
    assert sorted(flat) == sorted(x.name for x in table if x.process)
    assert [[x.name for x in g] for g in groups[1:]] == [["recorder"], ["router"]]
    first = groups[0]
    assert first[0].name == "target"
    assert [x.stage for x in first] == sorted((x.stage for x in first), reverse=True)
    assert {x.service for x in first} == {"target", "anchor", "mobile", "navigator", "fusion"}


def test_compose_depends_on_is_the_previous_roles_and_the_router(table):
    n = by_name(table)
    procs = [x for x in table if x.process]
    assert topology.depends_on(procs, n["router"]) == []
    assert topology.depends_on(procs, n["recorder"]) == ["router"]
    assert topology.depends_on(procs, n["fusion"]) == ["recorder", "router"]
    assert topology.depends_on(procs, n["anchor-2"]) == ["navigator", "router"]
    deps = topology.depends_on(procs, n["target"])
    assert set(deps) == {x.name for x in procs if x.service in ("anchor", "mobile")} | {
        "router"}


def _grants(policy: dict, cn: str, message: str) -> list[str]:
    """Key expressions an ingress `message` from the subject `cn` is allowed on."""
    rules = {r["id"]: r for r in policy["rules"]}
    subjects = {s["id"] for s in policy["subjects"] if cn in s["cert_common_names"]}
    out = []
    for pol in policy["policies"]:
        if subjects & set(pol["subjects"]):
            for rid in pol["rules"]:
                r = rules[rid]
                if "ingress" in r["flows"] and message in r["messages"]:
                    assert r["permission"] == "allow"
                    out += r["key_exprs"]
    return out


def allowed(policy: dict, cn: str, message: str, key: str) -> bool:
    """As Zenoh decides: some allow rule's key expression includes the message's."""
    return any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key))
               for k in _grants(policy, cn, message))


@pytest.fixture(scope="module")
def policy(table):
    return topology.access_policy(table, RUN)


def test_policy_is_default_deny_with_a_subject_per_certificate(policy, table):
    assert policy["enabled"] is True and policy["default_permission"] == "deny"
    cns = [s["cert_common_names"] for s in policy["subjects"]]
    assert all(len(c) == 1 for c in cns)
    # client mode: the router enforces, it is no subject of its own policy
    # (and the read-only observer's, which no table lists: ops, issue 15.7)
    assert {c[0] for c in cns} == {x.common_name for x in table if not x.relays} | {
        "observer-0"}
    assert all(r["permission"] == "allow" for r in policy["rules"])
    ids = [r["id"] for r in policy["rules"]]
    assert len(ids) == len(set(ids))
    for r in policy["rules"]:  # nothing outside the run's prefix
        assert all(k.startswith(f"toatrack/{RUN}/") for k in r["key_exprs"])


def test_each_role_puts_only_on_its_own_keys(policy):
    k = messages.Keys(RUN)
    own = {"anchor-3": [k.toa("anchor/3", "target/0"), k.toa("anchor/3", "mobile/0")],
           "mobile-0": [k.truth("mobile/0"), k.toa("mobile/0", "target/0")],
           "target-0": [k.truth("target/0")], "fusion-0": [k.estimate()],
           "navigator-0": [k.cmd("mobile/0")]}
    every = sorted({key for keys in own.values() for key in keys}
                   | {k.toa("anchor/4", "target/0"), k.truth("mobile/1"), k.cmd("mobile/1")})
    for cn, keys in own.items():
        for key in every:
            # the navigator commands every mobile; everyone else only its own keys
            expect = key in keys or (cn == "navigator-0" and "/cmd/" in key)
            assert allowed(policy, cn, "put", key) == expect, (cn, key)
    for cn in ("recorder-0", "launch-0"):
        assert not _grants(policy, cn, "put")


def test_health_tokens_queryables_and_replies_only_on_the_own_key(policy):
    k = messages.Keys(RUN)
    for msg in ("liveliness_token", "declare_queryable", "reply"):
        assert allowed(policy, "anchor-3", msg, k.health("anchor", 3))
        assert not allowed(policy, "anchor-3", msg, k.health("anchor", 99))  # phantom
        assert not allowed(policy, "anchor-3", msg, k.health("target", 0))
        assert allowed(policy, "target-0", msg, k.health("target", 0))


def test_policy_grants_every_declaration_the_services_make(policy):
    """Every subscriber, query and liveliness declaration in the services' code."""
    k = messages.Keys(RUN)
    uses = [("recorder-0", "declare_subscriber", k.all()),
            ("recorder-0", "declare_liveliness_subscriber", k.health_all()),
            ("recorder-0", "query", k.health_all("fusion")),
            ("fusion-0", "declare_subscriber", k.toa_all()),
            ("fusion-0", "declare_subscriber", k.cmd_all()),
            ("fusion-0", "declare_liveliness_subscriber", f"{k.health_all('anchor')}/**"),
            # a restart's state from the run's store (services/state.py)
            ("fusion-0", "query", k.estimate_all()), ("fusion-0", "query", k.cmd_all()),
            ("fusion-0", "query", k.toa_all()), ("mobile-0", "query", k.truth("mobile/0")),
            *[("recorder-0", m, key) for key in state.served_keys(k)
              for m in ("declare_queryable", "reply")],
            ("navigator-0", "declare_subscriber", k.estimate_all()),
            ("anchor-3", "declare_subscriber", k.truth_all()),
            ("mobile-0", "declare_subscriber", k.cmd("mobile/0")),
            ("mobile-0", "declare_subscriber", k.truth("target/0")),
            ("launch-0", "declare_subscriber", k.estimate_all()),
            ("launch-0", "liveliness_query", k.health_all()),
            ("launch-0", "query", k.health("fusion", 0))]
    for cn in ("anchor-3", "mobile-0", "fusion-0", "navigator-0", "recorder-0", "target-0"):
        uses += [(cn, "query", k.health_all()), (cn, "query", k.health_all("target"))]
        service, _, ident = cn.partition("-")  # and its planned-stop announcement
        uses.append((cn, "liveliness_token", f"{k.health(service, ident)}/stopping"))
    for cn, msg, key in uses:
        assert allowed(policy, cn, msg, key), (cn, msg, key)
    # and subscriptions stay within what a role consumes
    assert not allowed(policy, "anchor-3", "declare_subscriber", k.all())
    assert not allowed(policy, "mobile-0", "declare_subscriber", k.cmd("mobile/1"))
    assert not allowed(policy, "navigator-0", "declare_subscriber", k.truth_all())
    # the store serves no truth of the target, and only the recorder serves
    assert not allowed(policy, "recorder-0", "declare_queryable", k.truth("target/0"))
    assert not allowed(policy, "anchor-3", "declare_queryable", k.toa_all())
    assert not allowed(policy, "mobile-0", "query", k.truth("mobile/1"))
    assert not allowed(policy, "anchor-3", "liveliness_token", f"{k.health('anchor', 4)}/stopping")


def test_peer_mode_policy_makes_the_router_a_subject_that_forwards(table):
    pol = topology.access_policy(table, RUN, peers=True)
    assert "router-0" in {s["cert_common_names"][0] for s in pol["subjects"]}
    assert allowed(pol, "router-0", "put", messages.Keys(RUN).toa("anchor/4", "target/0"))
    assert not allowed(pol, "anchor-3", "put", messages.Keys(RUN).toa("anchor/4", "target/0"))


def test_zenoh_accepts_the_policy(policy):
    import json

    conf = zenoh.Config()
    conf.insert_json5("access_control", json.dumps(policy))
    assert json.loads(conf.get_json("access_control/default_permission")) == "deny"


def test_service_argv_carries_secure_flags(table):
    n = by_name(table)
    argv = topology.service_argv(n["anchor-3"], scenario="example1", run_id="r", speed="5",
                                 router="tls/127.0.0.1:1", secure="/s", secure_mode="client")
    assert argv[:2] == ["-e", "tls/127.0.0.1:1"]
    assert argv[argv.index("--secure") + 1] == "/s"
    assert argv[argv.index("--secure-mode") + 1] == "client"
    plain = topology.service_argv(n["anchor-3"], scenario="example1", run_id="r", speed="5",
                                  router="tcp/127.0.0.1:1")
    assert "--secure" not in plain
