"""The service graph (dlfo.runtime.graph) and the access-control lists generated from it (dlfo.runtime.acl)."""

from __future__ import annotations

import ast
import json

import pytest

from dlfo.runtime import acl, graph
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import REPO


def test_the_graph_is_consistent():
    assert graph.problems() == []


def test_every_topic_has_a_publisher_and_a_reader():
    for x in graph.all_topics():
        assert graph.publishers(x.name), x.name
        assert [r for r in graph.readers(x.name) if graph.role(r).reads is not None or r == "recorder"], x.name


def test_a_topic_without_a_declared_publisher_is_refused(monkeypatch):
    orphan = topics.Topic("orphan/thing", m.Diagnostic, "event")
    monkeypatch.setitem(topics.ALL_TOPICS, orphan.name, orphan)
    assert any("orphan/thing" in p and "no publisher" in p for p in graph.problems())
    with pytest.raises(graph.GraphError, match="orphan/thing"):
        graph.check()
    with pytest.raises(graph.GraphError):
        acl.generate(REPO / "deploy" / "zenoh", check=True)


def _topics_defined_in_sources() -> set[str]:
    """Names of every ``Topic("<literal>", ...)`` in the package sources."""
    found: set[str] = set()
    for path in [*(REPO / "shared").rglob("*.py"), *(REPO / "services").rglob("*.py")]:
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "Topic"
                    and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
                found.add(node.args[0].value)
    return found


def test_every_topic_defined_anywhere_is_in_the_graph():
    defined = _topics_defined_in_sources()
    assert {"cmd/wheels", "state/odom"} <= defined  # the scan sees topics.py and the bridge
    known = {x.name for x in graph.all_topics()}
    assert defined - known == set(), "declare the topic in dlfo.wire.topics and its publisher in dlfo.runtime.graph"


def test_the_checked_in_router_configs_are_generated_from_the_graph():
    assert acl.generate(REPO / "deploy" / "zenoh", check=True) == [], "run `dlfo acl generate`"


def _without_none(tree):
    if isinstance(tree, dict):
        return {k: _without_none(v) for k, v in tree.items() if v is not None}
    if isinstance(tree, list):
        return [_without_none(v) for v in tree]
    return tree


@pytest.mark.parametrize("host", graph.HOSTS)
def test_generated_list_is_default_deny_and_only_publishers_write(host):
    ac = acl.access_control(host)
    assert ac["enabled"] is True and ac["default_permission"] == "deny"
    assert all(rule["permission"] == "allow" for rule in ac["rules"])
    rules = {rule["id"]: rule for rule in ac["rules"]}
    policies = {p["id"]: p for p in ac["policies"]}
    write = {"put", "delete", "reply", "declare_queryable"}
    for r in graph.ROLES:
        assert {s["id"]: s for s in ac["subjects"]}[r.name]["cert_common_names"] == [r.name]
        written = set()
        for rid in policies[r.name]["rules"]:
            rule = rules[rid]
            if "ingress" in rule["flows"] and write & set(rule["messages"]):
                written |= set(rule["key_exprs"])
        allowed = {acl.data_key(x) for x in r.published()} | {
            acl.plumbing_key(x) for x in r.published() if acl.plumbing_key(x)}
        assert written == allowed, r.name
    assert policies["tools"]["rules"] and not any(
        "ingress" in rules[rid]["flows"] and write & set(rules[rid]["messages"]) for rid in policies["tools"]["rules"])
    assert "dlfo/*/cmd/wheels" not in {k for rid in policies["learner"]["rules"] if rid.endswith("/publish")
                                       for k in rules[rid]["key_exprs"]}
    # the other host's router relays exactly what the identities hosted there may do
    other = "workstation" if host == "robot" else "robot"
    peer = graph.ROUTER_IDENTITIES[other]
    relayed = set(policies[peer]["rules"]) - {f"{peer}/routes"}
    assert relayed == {rid for r in graph.hosted_on(other) for rid in policies[r.name]["rules"]}
    assert set(rules[f"{peer}/routes"]["messages"]) <= {"declare_subscriber", "declare_queryable",
                                                        "declare_liveliness_subscriber"}
    assert graph.ROUTER_IDENTITIES[host] not in policies


@pytest.mark.parametrize("host", graph.HOSTS)
def test_zenoh_reads_the_rendered_config_as_generated(host):
    import zenoh

    conf = zenoh.Config.from_json5(acl.render(host))
    want = acl.router_config(host)
    for key in ("access_control", "transport/link/tls", "listen/endpoints", "mode"):
        got = _without_none(json.loads(conf.get_json(key)))
        node = want
        for part in key.split("/"):
            node = node[part]
        assert got == node, key


def test_pki_issues_one_identity_per_role_and_router():
    from dlfo.runtime.pki import DEFAULT_SERVICES

    assert set(DEFAULT_SERVICES) == {r.name for r in graph.ROLES} | set(graph.ROUTER_IDENTITIES.values())


def test_services_read_what_the_graph_says_they_read():
    from dlfo_services.view.server import VIEW_TOPICS

    assert {x.name for x in VIEW_TOPICS} | {"lidar/points"} == {x.name for x in graph.role("view").reads}
    ctl = graph.role("controller")
    for source in ("truth", "lidar_odom", "odom"):
        assert ctl.reads_name(f"state/{source}")
    assert graph.publishers("model/weights") == ["learner"]
    assert not graph.role("tools").published()
    assert graph.reads("view", "status/controller") and not graph.reads("controller", "status/learner")


def test_markdown_table_lists_every_topic():
    text = graph.markdown_table()
    for name in topics.ALL_TOPICS:
        assert f"`{name}`" in text
    assert "`status/<service>`" in text


def _bus_calls(service: str) -> tuple[set[str], set[str]]:
    """The topics a service's code subscribes to and publishes, by their ``topics.NAME``
    constants as the first argument of ``.subscribe(`` / ``.publisher(`` (a topic chosen at run
    time, e.g. from the config, is not seen here). A service's benchmark is left out: it runs
    as a tool of its own, beside the service."""
    subscribed: set[str] = set()
    published: set[str] = set()
    for path in (REPO / "services" / "dlfo_services" / service).rglob("*.py"):
        if path.stem.startswith("bench"):
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.args):
                continue
            arg = node.args[0]
            if not (isinstance(arg, ast.Attribute) and isinstance(arg.value, ast.Name) and arg.value.id == "topics"):
                continue
            name = getattr(topics, arg.attr).name
            if node.func.attr == "subscribe":
                subscribed.add(name)
            elif node.func.attr == "publisher":
                published.add(name)
    return subscribed, published


SERVICES_ON_THE_BUS = ("sim_robot", "ros2_bridge", "lidar_ingest", "registration", "controller", "learner")


@pytest.mark.parametrize("service", SERVICES_ON_THE_BUS)
def test_what_a_service_subscribes_to_and_publishes_is_what_the_graph_says(service):
    """The graph is checked against the services' own code: a subscription or publisher the
    graph does not list would be refused by the routers' access control."""
    subscribed, published = _bus_calls(service)
    role = graph.role(service)
    assert published, f"no publisher found in {service}'s code"
    assert {x for x in subscribed if not role.reads_name(x)} == set(), f"{service} reads topics its graph row lacks"
    unlisted = {x for x in published if not role.publishes_name(x)}
    assert unlisted == set(), f"{service} publishes topics its graph row lacks"
    declared = {x.name for x in role.publishes}
    assert declared - published == set(), f"{service}'s graph row lists topics its code never publishes"
