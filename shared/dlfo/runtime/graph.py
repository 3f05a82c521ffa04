"""The service graph: who publishes each topic, and who reads it.

One table (:data:`ROLES`) names every identity of a deployment (a service, a driver tool,
the read-only tools) with the host it runs on, the topics it publishes and the topics it
reads. Everything that decides who may do what is derived from it:

- the routers' access-control lists (:mod:`dlfo.runtime.acl`, ``dlfo acl generate``), so an
  identity may publish only what its service publishes and read only what it reads;
- the PKI identities (:data:`dlfo.runtime.pki.DEFAULT_SERVICES` holds one per role);
- the checks of ``tests/unit/core/test_service_graph.py``: every topic has a publisher,
  every topic a role names exists, and what each service's code subscribes to and
  publishes is what its row says.

Every service also publishes its own ``status/<name>`` and ``diagnostics``, and declares
the liveliness tokens ``alive/<name>`` and ``ready/<name>`` (:class:`dlfo.runtime.bus.Bus`); the
table says so once, with ``service=True``, instead of on every row.

A topic is added in :mod:`dlfo.wire.topics` *and* here, on the row of the service that
publishes it and on the rows of those that read it; a topic without a publisher fails
the tests, and the routers refuse it until the ACLs are generated again.

``dlfo acl table`` prints the table as Markdown.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from dlfo.wire import topics as t
from dlfo.wire.topics import Topic

Host = Literal["robot", "workstation"]
HOSTS: tuple[Host, ...] = ("robot", "workstation")


class GraphError(ValueError):
    """The service graph is inconsistent (a topic without publisher, an unknown topic)."""


@dataclass(frozen=True)
class Role:
    """One identity of a deployment: its certificate's common name is ``name``.

    ``reads=None`` reads every topic (the recorder and the read-only tools).
    """

    name: str
    hosts: tuple[Host, ...]
    summary: str
    publishes: tuple[Topic, ...] = ()
    reads: tuple[Topic, ...] | None = ()
    #: A service: publishes status/<name> and diagnostics, declares alive/ready tokens.
    service: bool = True
    #: May ask who is alive and ready (liveliness queries and subscriptions).
    presence: bool = False

    @property
    def status(self) -> Topic:
        return t.status_topic(self.name)

    def published(self) -> tuple[Topic, ...]:
        """Every topic this identity publishes, its status and diagnostics included."""
        own = (self.status, t.DIAGNOSTICS) if self.service else ()
        return tuple(dict.fromkeys((*self.publishes, *own)))

    def read(self) -> tuple[Topic, ...]:
        """Every topic this identity reads (all of them for ``reads=None``)."""
        return all_topics() if self.reads is None else self.reads

    def publishes_name(self, name: str) -> bool:
        return any(x.name == name for x in self.published())

    def reads_name(self, name: str) -> bool:
        return self.reads is None or any(x.name == name for x in self.reads)


#: The services' status topics, read by whoever watches the system.
_STATUS_READERS = ("recorder", "view", "tools", "operator")

ROLES: tuple[Role, ...] = (
    Role("sim_robot", ("robot",), "the simulated robot (MuJoCo)",
         publishes=(t.LIDAR_POINTS, t.STATE_TRUTH, t.WHEELS_ODOM, t.SIM_CLOCK, t.ROBOT_APPLIED),
         reads=(t.CMD_WHEELS, t.SIM_COMMAND)),
    Role("ros2_bridge", ("robot",), "a ROS 2 robot's topics on the bus",
         publishes=(t.LIDAR_POINTS, t.STATE_TRUTH, t.STATE_ODOM, t.WHEELS_ODOM, t.ROBOT_APPLIED),
         reads=(t.CMD_WHEELS, t.SIM_COMMAND)),
    Role("lidar_ingest", ("robot",), "filters raw sweeps into scans",
         publishes=(t.LIDAR_SCAN,), reads=(t.LIDAR_POINTS,)),
    Role("registration", ("robot",), "scan registration (with motion de-skew): correspondences and LiDAR odometry",
         publishes=(t.REGISTRATION_PAIRS, t.STATE_LIDAR_ODOM),
         reads=(t.LIDAR_SCAN, t.CMD_WHEELS, t.COLLECT_EVENTS, t.SIM_COMMAND, t.RUN_PHASE)),
    Role("controller", ("robot",), "IDA-PBC on the current model: the only automatic driver",
         publishes=(t.CMD_WHEELS, t.CONTROLLER_STATUS, t.MODEL_CHANGE),
         reads=(t.STATE_TRUTH, t.STATE_LIDAR_ODOM, t.STATE_ODOM, t.REFERENCE, t.MODEL_WEIGHTS,
                t.CONTROLLER_COMMAND)),
    Role("learner", ("workstation",), "trains the model; the only publisher of models",
         publishes=(t.MODEL_WEIGHTS,),
         reads=(t.REGISTRATION_PAIRS, t.ROBOT_APPLIED, t.COLLECT_EVENTS, t.CMD_WHEELS, t.STATE_TRUTH,
                t.MODEL_CHANGE)),
    Role("operator", ("robot", "workstation"),
         "runs experiments (dlfo collect, the demo's driver): drives excitation, resets the "
         "simulator, sets references, (de)activates the controller and selects its model",
         publishes=(t.CMD_WHEELS, t.SIM_COMMAND, t.COLLECT_EVENTS, t.REFERENCE, t.CONTROLLER_COMMAND,
                    t.RUN_PHASE),
         reads=None, presence=True),
    Role("teleop", ("workstation",), "drives by hand (dlfo teleop): wheel commands only",
         publishes=(t.CMD_WHEELS,), reads=(t.WHEELS_ODOM,)),
    Role("recorder", ("robot", "workstation"), "records everything to MCAP", reads=None),
    Role("view", ("workstation",), "the live view (Foxglove); commands nothing",
         reads=(t.STATE_TRUTH, t.STATE_LIDAR_ODOM, t.LIDAR_POINTS, t.LIDAR_SCAN, t.CMD_WHEELS,
                t.CONTROLLER_STATUS, t.REFERENCE, t.DIAGNOSTICS, t.MODEL_WEIGHTS, t.ROBOT_APPLIED,
                t.WHEELS_ODOM, t.REGISTRATION_PAIRS, t.COLLECT_EVENTS, t.RUN_PHASE, t.SIM_CLOCK,
                t.SIM_COMMAND, t.CONTROLLER_COMMAND, t.MODEL_CHANGE)),
    Role("tools", ("workstation",), "dlfo status / echo / topics / hz: reads everything, writes nothing",
         reads=None, service=False, presence=True),
)

ROLES_BY_NAME: dict[str, Role] = {r.name: r for r in ROLES}

#: The routers' own identities (they relay, see :mod:`dlfo.runtime.acl`).
ROUTER_IDENTITIES: dict[Host, str] = {"robot": "router-robot", "workstation": "router-workstation"}


def role(name: str) -> Role:
    if name in ROLES_BY_NAME:
        return ROLES_BY_NAME[name]
    raise GraphError(f"no role {name!r} in the service graph; known: {', '.join(r.name for r in ROLES)}")


def all_topics() -> tuple[Topic, ...]:
    """Every topic of the graph: the named topics and each service's status topic."""
    return (*t.ALL_TOPICS.values(), *(r.status for r in ROLES if r.service))


def publishers(name: str) -> list[str]:
    """Roles that publish the topic ``name``."""
    return [r.name for r in ROLES if r.publishes_name(name)]


def readers(name: str) -> list[str]:
    """Roles that read the topic ``name`` (explicitly, or by reading everything)."""
    extra = set(_STATUS_READERS) if name.startswith("status/") else set()
    return [r.name for r in ROLES if r.reads_name(name) or r.name in extra]


def reads(role_name: str, topic_name: str) -> bool:
    """Whether ``role_name`` may read ``topic_name`` (status topics: the watchers)."""
    return role_name in readers(topic_name)


def read_topics(r: Role) -> tuple[Topic, ...]:
    """What ``r`` reads, the status topics of every service included for the watchers."""
    if r.reads is None:
        return all_topics()
    status = tuple(x.status for x in ROLES if x.service) if r.name in _STATUS_READERS else ()
    return tuple(dict.fromkeys((*r.reads, *status)))


def hosted_on(host: Host) -> list[Role]:
    return [r for r in ROLES if host in r.hosts]


def problems() -> list[str]:
    """Everything wrong with the graph, as sentences (empty: consistent)."""
    out = []
    known = {x.name for x in all_topics()}
    names = [r.name for r in ROLES]
    for dup in sorted({n for n in names if names.count(n) > 1}):
        out.append(f"role {dup!r} appears twice")
    for x in all_topics():
        if not publishers(x.name):
            out.append(f"topic {x.name!r} has no publisher in dlfo.runtime.graph.ROLES")
    for r in ROLES:
        for x in (*r.publishes, *(r.reads or ())):
            if x.name not in known:
                out.append(f"role {r.name!r} names {x.name!r}, which dlfo.wire.topics does not define")
            elif t.ALL_TOPICS.get(x.name, x) != x:
                out.append(f"role {r.name!r} names {x.name!r} with another type or class than dlfo.wire.topics")
        if not r.hosts:
            out.append(f"role {r.name!r} runs on no host")
    return out


def check() -> None:
    """Raise :class:`GraphError` listing every problem of the graph."""
    found = problems()
    if found:
        raise GraphError("; ".join(found))


def markdown_table() -> str:
    """Topic | class | published by | read by, one row per topic."""
    lines = ["| topic | class | published by | read by |", "| --- | --- | --- | --- |"]
    everyone = {r.name for r in ROLES if r.reads is None}
    for x in all_topics():
        if x.name.startswith("status/") and x.name != f"status/{ROLES[0].name}":
            continue
        name = "status/<service>" if x.name.startswith("status/") else x.name
        pubs = "each service (its own)" if x.name.startswith("status/") else ", ".join(publishers(x.name))
        if x.name == t.DIAGNOSTICS.name:
            pubs = "every service"
        explicit = [n for n in readers(x.name) if n not in everyone]
        lines.append(f"| `{name}` | {x.delivery} | {pubs} | {', '.join(explicit + ['all-readers'])} |")
    lines.append("")
    lines.append(f"all-readers: {', '.join(sorted(everyone))} (they read every topic).")
    return "\n".join(lines) + "\n"
