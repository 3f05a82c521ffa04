"""Router access-control lists generated from the service graph (``dlfo acl generate``).

The secured routers (``deploy/zenoh/robot-secure.json5`` and
``deploy/zenoh/workstation-secure.json5``) are written by this module from
:data:`dlfo.runtime.graph.ROLES`, so who may do what cannot drift from what the services do:

- default deny: a message no rule allows is dropped, in both directions;
- each identity (the common name of its certificate) may put, delete, reply and declare
  queryables only on the keys of the topics its service publishes, plus its own
  ``status/<name>``, ``diagnostics`` and ``alive|ready/<name>`` tokens;
- it may subscribe to, and receives, only the topics it reads (the recorder, the
  operator and the read-only ``tools`` read everything);
- the other host's router is trusted with the union of what the identities hosted there
  may send and receive (it enforces the same list for its own clients), and relays
  declarations (subscriptions, queryables) both ways.

How zenoh 1.x evaluates the list: a link matches every subject whose fields it satisfies
(here: the certificate's common name). A message passes when one matched subject's
policy has an allow rule whose key expression *includes* the message's key expression
(for a subscription, the subscribed expression: a rule on ``dlfo/*/cmd/wheels`` does not
allow subscribing to ``dlfo/**``). ``**`` never matches a chunk that starts with ``@``,
so the advanced publisher's plumbing (``<key>/@adv/...``: the cache queryable, heartbeats,
publisher and subscriber detection tokens) is listed for each journal and artifact topic.

Command line::

    dlfo acl generate            # rewrite deploy/zenoh/{robot,workstation}-secure*.json5
    dlfo acl generate --check    # exit 1 if the checked-in files differ (CI)
    dlfo acl table               # the service graph as a Markdown table
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dlfo.runtime import graph
from dlfo.runtime.graph import Host, Role
from dlfo.wire.topics import KEY_ROOT, Topic

#: Where the generated router configurations go, relative to the repository root.
DEFAULT_OUT_DIR = Path("deploy/zenoh")
#: Certificate folder written into the configurations (relative to the working directory).
PKI_DIR = "deploy/security/pki"
ROUTER_PORT = 7448
LISTEN: dict[Host, str] = {"robot": f"tls/0.0.0.0:{ROUTER_PORT}", "workstation": f"tls/127.0.0.1:{ROUTER_PORT}"}
#: The workstation's router connects here; replace ROBOT_ADDRESS with the robot's name or IP.
ROBOT_ENDPOINT = f"tls/ROBOT_ADDRESS:{ROUTER_PORT}"
#: Both routers on one machine (the two-router profiles): the workstation's listens here.
LOCAL_WORKSTATION_LISTEN = f"tls/127.0.0.1:{ROUTER_PORT + 1}"
LOCAL_ROBOT_ENDPOINT = f"tls/127.0.0.1:{ROUTER_PORT}"

#: Messages that write data or answer queries: only a topic's publishers send them.
WRITE = ("put", "delete", "reply", "declare_queryable")
#: Declarations a publisher receives: who subscribes, queries into its cache, who is there.
PUBLISH_ROUTES = ("declare_subscriber", "declare_queryable", "query", "liveliness_token",
                  "declare_liveliness_subscriber")
#: Declarations and queries of a reader (subscribing, fetching history, watching publishers).
SUBSCRIBE = ("declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query")
#: What a reader receives.
DELIVER = ("put", "delete", "reply", "liveliness_token", "declare_queryable")
#: Declarations that say where data is wanted. A client's declared publisher sends only
#: where a matching subscription is known to it, and a reader of everything subscribes
#: to ``dlfo/**``, which no rule on one topic includes: publishers must learn of it.
ROUTES = ("declare_subscriber", "declare_queryable", "declare_liveliness_subscriber")
#: Liveliness keys of service presence.
PRESENCE_KEYS = (f"{KEY_ROOT}/*/alive/**", f"{KEY_ROOT}/*/ready/**")


def data_key(topic: Topic) -> str:
    return f"{KEY_ROOT}/*/{topic.name}"


def plumbing_key(topic: Topic, side: str = "") -> str | None:
    """The advanced publisher/subscriber key space of a journal or artifact topic
    (``side``: ``pub`` or ``sub`` for the detection tokens of that side only)."""
    if topic.delivery not in ("journal", "artifact"):
        return None
    return f"{KEY_ROOT}/*/{topic.name}/@adv/{side + '/' if side else ''}**"


def _tokens(topics: Iterable[Topic], side: str) -> list[str]:
    return [k for k in (plumbing_key(x, side) for x in topics) if k is not None]


def _keys(topics: Iterable[Topic], *, data: bool = True, plumbing: bool = True) -> list[str]:
    out: list[str] = []
    for x in topics:
        if data:
            out.append(data_key(x))
        adv = plumbing_key(x)
        if plumbing and adv is not None:
            out.append(adv)
    return list(dict.fromkeys(out))


@dataclass(frozen=True)
class Rule:
    id: str
    flows: tuple[str, ...]
    messages: tuple[str, ...]
    key_exprs: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"id": self.id, "permission": "allow", "flows": list(self.flows),
                "messages": list(self.messages), "key_exprs": list(self.key_exprs)}


def role_rules(r: Role) -> list[Rule]:
    """The allow rules of one identity (see the module docstring)."""
    pub = r.published()
    write_keys = _keys(pub)
    rules: list[Rule] = []
    if write_keys:
        rules.append(Rule(f"{r.name}/publish", ("ingress",), WRITE, tuple(write_keys)))
        rules.append(Rule(f"{r.name}/publish-routes", ("egress",), PUBLISH_ROUTES, tuple(write_keys)))
        rules.append(Rule(f"{r.name}/wildcard-routes", ("egress",), ROUTES, (f"{KEY_ROOT}/**",)))
    own_plumbing = _keys(pub, data=False)
    if own_plumbing:
        # its cache's presence token, and watching for subscribers that want history
        rules.append(Rule(f"{r.name}/publisher-token", ("ingress",), ("liveliness_token",),
                          tuple(_tokens(pub, "pub"))))
        rules.append(Rule(f"{r.name}/publisher-detection", ("ingress",), SUBSCRIBE, tuple(own_plumbing)))
    read = graph.read_topics(r)
    read_keys = [f"{KEY_ROOT}/**", *_keys(read, data=False)] if r.reads is None else _keys(read)
    if read_keys:
        rules.append(Rule(f"{r.name}/subscribe", ("ingress",), SUBSCRIBE, tuple(read_keys)))
        rules.append(Rule(f"{r.name}/deliver", ("egress",), DELIVER, tuple(read_keys)))
    sub_tokens = _tokens(read, "sub")
    if sub_tokens:
        rules.append(Rule(f"{r.name}/subscriber-token", ("ingress",), ("liveliness_token",), tuple(sub_tokens)))
    if r.service:
        tokens = (f"{KEY_ROOT}/*/alive/{r.name}", f"{KEY_ROOT}/*/ready/{r.name}")
        rules.append(Rule(f"{r.name}/presence-tokens", ("ingress",), ("liveliness_token",), tokens))
    if r.presence:
        rules.append(Rule(f"{r.name}/presence-query", ("ingress",),
                          ("liveliness_query", "declare_liveliness_subscriber"), PRESENCE_KEYS))
        rules.append(Rule(f"{r.name}/presence-answers", ("egress",), ("liveliness_token", "reply"), PRESENCE_KEYS))
    return rules


def access_control(host: Host) -> dict[str, Any]:
    """The ``access_control`` section of ``host``'s router."""
    rules: list[Rule] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    by_role: dict[str, list[str]] = {}
    for r in graph.ROLES:
        mine = role_rules(r)
        rules += mine
        by_role[r.name] = [x.id for x in mine]
        subjects.append({"id": r.name, "cert_common_names": [r.name]})
        policies.append({"id": r.name, "rules": by_role[r.name], "subjects": [r.name]})
    other: Host = "workstation" if host == "robot" else "robot"
    peer = graph.ROUTER_IDENTITIES[other]
    # The other router relays its clients' declarations, wildcards included, both ways;
    # data only as far as the identities hosted there may send and receive it.
    routes = Rule(f"{peer}/routes", ("ingress", "egress"), ROUTES,
                  (f"{KEY_ROOT}/**", *_keys(graph.all_topics(), data=False)))
    rules.append(routes)
    relayed = list(dict.fromkeys(rid for r in graph.hosted_on(other) for rid in by_role[r.name]))
    subjects.append({"id": peer, "cert_common_names": [peer]})
    policies.append({"id": peer, "rules": [routes.id, *relayed], "subjects": [peer]})
    return {"enabled": True, "default_permission": "deny", "rules": [x.as_dict() for x in rules],
            "subjects": subjects, "policies": policies}


def router_config(host: Host, *, one_machine: bool = False) -> dict[str, Any]:
    """The whole secured router configuration of ``host`` (``one_machine``: the
    workstation's router beside the robot's on one machine, on the next port)."""
    own = graph.ROUTER_IDENTITIES[host]
    listen = LOCAL_WORKSTATION_LISTEN if one_machine and host == "workstation" else LISTEN[host]
    conf: dict[str, Any] = {"mode": "router", "listen": {"endpoints": [listen]}}
    if host == "workstation":
        conf["connect"] = {"endpoints": [LOCAL_ROBOT_ENDPOINT if one_machine else ROBOT_ENDPOINT]}
    conf.update({
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "timestamping": {"enabled": {"router": True, "peer": True, "client": True}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": f"{PKI_DIR}/ca.pem",
            "listen_certificate": f"{PKI_DIR}/{own}.pem",
            "listen_private_key": f"{PKI_DIR}/{own}.key",
            "connect_certificate": f"{PKI_DIR}/{own}.pem",
            "connect_private_key": f"{PKI_DIR}/{own}.key",
            "enable_mtls": True,
            "verify_name_on_connect": True,
            "close_link_on_expiration": True,
        }}},
        "access_control": access_control(host),
    })
    return conf


_HEADER = {
    "robot": """\
// Zenoh router on the robot, secured: every link is mutual TLS, and the access-control
// list, generated from the service graph (dlfo.runtime.graph), decides what each identity may
// publish and read. Do not edit by hand: change shared/dlfo/runtime/graph.py and run `dlfo acl generate`.
//
// Start it from the repository root (certificate paths are relative to the working
// directory): dlfo router --config deploy/zenoh/robot-secure.json5
// Certificates: deploy/security/make-dev-pki.sh --host <robot name> --host <robot IP>
//
// There is no plain-TCP listener: services on the robot connect over TLS as well
// (bus.connect=[tls/127.0.0.1:7448], bus.mode=client), so each of them is identified by
// the common name (CN) of its certificate. Services must run in client mode: peers would
// exchange data directly and bypass the router, where the access control is enforced.
// The workstation's router (CN router-workstation) may relay what the identities hosted
// on the workstation may do; it enforces the same list for its own clients.
""",
    "workstation": """\
// Zenoh router on the workstation, secured: it serves the learner, the operator's tools
// and the live view over mutual TLS on loopback and connects to the robot's router over
// mutual TLS with its own certificate (CN router-workstation). Replace ROBOT_ADDRESS with
// a name or address that is in the robot router's certificate (make-dev-pki.sh --host).
// The access-control list is generated from the service graph (dlfo.runtime.graph). Do not edit
// by hand: change shared/dlfo/runtime/graph.py and run `dlfo acl generate`.
//
// Start it from the repository root (certificate paths are relative to the working
// directory): dlfo router --config deploy/zenoh/workstation-secure.json5
// Services connect with bus.mode=client and bus.connect=[tls/127.0.0.1:7448]. The robot's
// router (CN router-robot) may relay what the identities hosted on the robot may do.
""",
}


def _summary_comment() -> str:
    lines = ["//", "// Default deny. Who may publish (put, delete, reply, declare queryables) and read:"]
    for r in graph.ROLES:
        pub = ", ".join(x.name for x in r.publishes) or "nothing"
        read = "everything" if r.reads is None else ", ".join(x.name for x in r.reads) or "nothing"
        text = f"{r.name} ({'/'.join(r.hosts)}): publishes {pub}; reads {read}"
        lines += textwrap.wrap(text, _WIDTH - 3, initial_indent="//   ", subsequent_indent="//       ")
    lines.append("// Every service also publishes its status/<name> and diagnostics and declares its")
    lines.append("// alive/<name> and ready/<name> tokens; operator and tools may ask who is alive.")
    lines.append("// Teleop and the operator may put cmd/wheels at any time, like the controller: the")
    lines.append("// robot obeys the newest command. Deactivate the controller before driving by hand.")
    return "\n".join(lines) + "\n"


_WIDTH = 100


def _json5(obj: Any, indent: int = 0) -> str:
    """JSON5 with bare keys; a list of scalars, and a mapping that fits, on one line."""
    pad, inner = "  " * indent, "  " * (indent + 1)
    if isinstance(obj, dict):
        items = [f"{k}: {_json5(v, indent + 1)}" for k, v in obj.items()]
        flat = "{ " + ", ".join(items) + " }"
        if "\n" not in flat and len(pad) + len(flat) <= _WIDTH:
            return flat
        return "{\n" + "".join(f"{inner}{item},\n" for item in items) + pad + "}"
    if isinstance(obj, list):
        if all(not isinstance(v, (dict, list)) for v in obj):
            return "[" + ", ".join(json.dumps(v) for v in obj) + "]"
        return "[\n" + "".join(f"{inner}{_json5(v, indent + 1)},\n" for v in obj) + pad + "]"
    return json.dumps(obj)


_ONE_MACHINE_HEADER = """\
// Zenoh router of the workstation for both hosts on ONE machine (the two-router profiles,
// deploy/profiles/two-router-*.yaml): the same access-control list and identities as
// workstation-secure.json5, listening on tls/127.0.0.1:7449 and connected to the robot's
// router on tls/127.0.0.1:7448. Generated by `dlfo acl generate`: do not edit by hand.
"""


def render(host: Host, *, one_machine: bool = False) -> str:
    """The text of ``deploy/zenoh/<host>-secure.json5`` (a comment header, then JSON5)."""
    header = _ONE_MACHINE_HEADER if one_machine else _HEADER[host]
    return header + _summary_comment() + _json5(router_config(host, one_machine=one_machine)) + "\n"


#: File name -> (host, one machine) of every generated configuration.
OUTPUTS: dict[str, tuple[Host, bool]] = {
    "robot-secure.json5": ("robot", False),
    "workstation-secure.json5": ("workstation", False),
    "workstation-secure-local.json5": ("workstation", True),
}


def generate(out_dir: Path = DEFAULT_OUT_DIR, *, check: bool = False) -> list[Path]:
    """Write the routers' configurations (``check``: only compare); returns the files
    that differ from what the graph gives (for ``check``) or that were written."""
    graph.check()
    changed: list[Path] = []
    for name, (host, one_machine) in OUTPUTS.items():
        path = Path(out_dir) / name
        text = render(host, one_machine=one_machine)
        current = path.read_text() if path.exists() else None
        if current == text:
            continue
        changed.append(path)
        if not check:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    return changed


def cli_acl(args: argparse.Namespace) -> int:
    """``dlfo acl generate|table``."""
    if args.action == "table":
        print(graph.markdown_table(), end="")
        return 0
    try:
        changed = generate(Path(args.out), check=args.check)
    except graph.GraphError as exc:
        print(f"dlfo acl: {exc}", file=sys.stderr)
        return 2
    if args.check:
        for path in changed:
            print(f"{path} differs from the service graph; run `dlfo acl generate`", file=sys.stderr)
        return 1 if changed else 0
    for path in changed:
        print(f"wrote {path}")
    if not changed:
        print("router access-control lists are up to date")
    return 0

