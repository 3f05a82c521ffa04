"""Every identity x every key, both directions, through the robot's secured router.

The router runs the checked-in ``deploy/zenoh/robot-secure.json5`` (mutual TLS, the
access-control list generated from :mod:`dlfo.runtime.graph`), with only its port and the
certificate folder substituted. One client session per identity of the graph, plus an
``intruder`` certified by the same CA: each subscribes to every key (those that read
everything to ``dlfo/<robot>/**``, as the recorder does) and publishes a message tagged
with its name on every key, from declared publishers, all at once. A receiver R gets the message of
a sender P on key K exactly when the graph lets P publish K and R read K. Each topic has
a publisher and ``tools`` reads everything (both checked by the graph's unit tests), so
every allowed write and every allowed read is seen at least once; everything else must
not arrive.

Liveliness tokens likewise: each identity declares the presence tokens of every service
(on a robot id of its own, so the key names the declarer); only its own pass.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from dlfo.config import BusSection
from dlfo.runtime import graph
from dlfo.runtime.bus import zenoh_config
from dlfo.runtime.pki import make_dev_pki
from tests.conftest import REPO, dlfo_argv, free_port, stop_process, wait_port

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

ROBOT_CONFIG = REPO / "deploy" / "zenoh" / "robot-secure.json5"
PKI_PREFIX = "deploy/security/pki/"
INTRUDER = "intruder"
IDENTITIES = [r.name for r in graph.ROLES] + [INTRUDER]
ARRIVAL_TIMEOUT_S = 20.0
ROUND_S = 0.2
#: Rounds published after every allowed pair has arrived, and the wait after them.
EXTRA_ROUNDS, SETTLE_S = 3, 1.0


def start_secure_router(tmp: Path, pki_dir: Path, template: Path, name: str,
                        replace: dict[str, str]):  # type: ignore[no-untyped-def]
    """Start a shipped secure router config with ports and certificate folder substituted."""
    import subprocess

    text = template.read_text()
    for old, new in {PKI_PREFIX: f"{pki_dir}/", **replace}.items():
        if old not in text:
            raise AssertionError(f"{template.name} no longer contains {old!r}")
        text = text.replace(old, new)
    conf = tmp / f"{name}.json5"
    conf.write_text(text)
    with open(tmp / f"{name}.log", "w") as log:
        return subprocess.Popen(dlfo_argv("router", "--config", str(conf)), stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("acl")
    make_dev_pki(out / "pki", [*graph.ROUTER_IDENTITIES.values(), *IDENTITIES], absolute_paths=True)
    return out


@pytest.fixture(scope="module")
def robot_router(pki) -> Iterator[str]:
    port = free_port()
    proc = start_secure_router(pki, pki / "pki", ROBOT_CONFIG, "robot",
                               {"tls/0.0.0.0:7448": f"tls/127.0.0.1:{port}"})
    try:
        wait_port(port)
        yield f"tls/127.0.0.1:{port}"
    finally:
        stop_process(proc)


def open_identity(pki: Path, name: str, endpoint: str) -> zenoh.Session:
    """A client session that presents the certificate of ``name``."""
    section = BusSection(mode="client", connect=[endpoint], zenoh_config=pki / "pki" / "zenoh" / f"{name}.json5")
    return zenoh.open(zenoh_config(section))


def _matrix_topics() -> list[str]:
    return [x.name for x in graph.all_topics()]


def _expected(topic_names: list[str]) -> dict[str, set[tuple[str, str]]]:
    """Receiver -> the (topic, sender) pairs it must get."""
    roles = {r.name: r for r in graph.ROLES}
    out: dict[str, set[tuple[str, str]]] = {n: set() for n in IDENTITIES}
    for receiver in IDENTITIES:
        for name in topic_names:
            if receiver not in roles or not graph.reads(receiver, name):
                continue
            for sender in graph.publishers(name):
                if sender != receiver:
                    out[receiver].add((name, sender))
    return out


def test_every_identity_publishes_and_reads_exactly_what_the_graph_allows(pki, robot_router):
    robot = "t" + uuid.uuid4().hex[:8]
    names = _matrix_topics()
    expected = _expected(names)
    received: dict[str, set[tuple[str, str]]] = {n: set() for n in IDENTITIES}
    lock = threading.Lock()
    prefix = f"dlfo/{robot}/"

    def sink(receiver: str):  # type: ignore[no-untyped-def]
        def on_sample(sample: zenoh.Sample) -> None:
            topic = str(sample.key_expr)[len(prefix):]
            with lock:
                received[receiver].add((topic, sample.payload.to_bytes().decode()))
        return on_sample

    with ExitStack() as stack:
        sessions = {n: open_identity(pki, n, robot_router) for n in IDENTITIES}
        for s in sessions.values():
            stack.callback(s.close)
        for n, s in sessions.items():
            # remote only: a session's own puts reach its subscribers without the router.
            # Those who read everything subscribe as the recorder does, to one wildcard.
            reads_all = n in graph.ROLES_BY_NAME and graph.role(n).reads is None
            for key in [prefix + "**"] if reads_all else [prefix + name for name in names]:
                s.declare_subscriber(key, sink(n), allowed_origin=zenoh.Locality.REMOTE)
            if n == INTRUDER:
                s.declare_subscriber(prefix + "**", sink(n), allowed_origin=zenoh.Locality.REMOTE)
        pubs = {n: [(s.declare_publisher(prefix + name), name) for name in names] for n, s in sessions.items()}

        def complete() -> bool:
            with lock:
                return all(expected[n] <= received[n] for n in IDENTITIES)

        deadline = time.monotonic() + ARRIVAL_TIMEOUT_S
        extra = EXTRA_ROUNDS
        while extra > 0:
            for sender, plist in pubs.items():
                for pub, _ in plist:
                    pub.put(sender.encode())
            time.sleep(ROUND_S)
            if complete():
                extra -= 1
            elif time.monotonic() > deadline:
                break
        time.sleep(SETTLE_S)
    with lock:
        missing = {n: sorted(expected[n] - received[n]) for n in IDENTITIES if expected[n] - received[n]}
        forbidden = {n: sorted(received[n] - expected[n]) for n in IDENTITIES if received[n] - expected[n]}
    assert not missing, f"allowed (topic, sender) pairs that did not arrive, per receiver: {missing}"
    assert not forbidden, f"forbidden (topic, sender) pairs that arrived, per receiver: {forbidden}"
    # the matrix is not trivial: every topic was written and read by someone, the
    # intruder got nothing, and tools (read-only) wrote nothing
    assert {t for pairs in expected.values() for t, _ in pairs} == set(names)
    assert received[INTRUDER] == set()
    assert all(sender != "tools" for pairs in received.values() for _, sender in pairs)


def test_each_service_declares_only_its_own_presence_tokens(pki, robot_router):
    robot = "t" + uuid.uuid4().hex[:8]
    services = [r.name for r in graph.ROLES if r.service]
    tokens = []
    with ExitStack() as stack:
        sessions = {n: open_identity(pki, n, robot_router) for n in IDENTITIES}
        for s in sessions.values():
            stack.callback(s.close)
        # the robot id carries the declarer, the last chunk the service it claims to be
        for i, (_n, s) in enumerate(sessions.items()):
            for svc in services:
                for kind in ("alive", "ready"):
                    tokens.append(s.liveliness().declare_token(f"dlfo/{robot}x{i}/{kind}/{svc}"))
        expected = {f"dlfo/{robot}x{i}/{kind}/{n}" for i, n in enumerate(IDENTITIES) if n in services
                    for kind in ("alive", "ready")}
        index = {n: i for i, n in enumerate(IDENTITIES)}
        own_tools = {k for k in expected if k.startswith(f"dlfo/{robot}x{index['tools']}/")}

        def look(querier: str) -> set[str]:
            """Tokens ``querier`` sees through the router (not the ones it declared itself,
            which its own session answers)."""
            own = f"dlfo/{robot}x{index[querier]}/"
            found = set()
            for kind in ("alive", "ready"):
                for reply in sessions[querier].liveliness().get(f"dlfo/*/{kind}/*", timeout=1.0):
                    key = str(reply.ok.key_expr) if reply.ok is not None else ""
                    if key.startswith(f"dlfo/{robot}x") and not key.startswith(own):
                        found.add(key)
            return found

        deadline = time.monotonic() + ARRIVAL_TIMEOUT_S
        while time.monotonic() < deadline and not expected - own_tools <= look("tools"):
            time.sleep(ROUND_S)
        time.sleep(SETTLE_S)
        seen_by = {q: look(q) for q in ("tools", "operator")}
        # presence is for the operator and the tools only
        hidden = look("controller")
    own_of = {q: {k for k in expected if k.startswith(f"dlfo/{robot}x{index[q]}/")} for q in seen_by}
    for querier, seen in seen_by.items():
        assert seen == expected - own_of[querier], querier
    assert hidden == set()

