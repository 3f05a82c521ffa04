"""The one configuration tree of the whole system.

Every command takes ``--config FILE`` (YAML) and any number of ``--set section.key=value``
overrides (the value is parsed as YAML, so ``--set bus.connect='[tcp/10.0.0.2:7447]'`` and
``--set learner.lr=0.01`` both work). Unknown keys and wrong types are refused with a
:class:`ConfigError` that names the key. ``dlfo config show`` prints the effective tree.

Sections are plain pydantic models with ``extra="forbid"``; the numerical cores never see
this object, only the keyword arguments their service unpacks from it.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError, model_validator

from dlfo.config.sections import (
    CollectSection,
    ControllerSection,
    DemoSection,
    IngestSection,
    LearnerSection,
    RecorderSection,
    RegistrationSection,
    Ros2BridgeSection,
    Section,
    SimSection,
    ViewSection,
)


class BusSection(Section):
    """How a service joins Zenoh."""

    robot_id: str = Field(default="jackal0", pattern=r"^[A-Za-z0-9_\-]+$")
    mode: Literal["peer", "client"] = "peer"
    #: Router endpoints to connect to (one router per host).
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    #: Endpoints this session listens on; empty lets Zenoh pick (peers) or none (clients).
    listen: list[str] = Field(default_factory=list)
    #: Zenoh's shared-memory pool of this session [MiB] (Zenoh's default, 16): payloads over
    #: 3 KB to sessions on the same host go through it instead of the socket (a 262 KB
    #: payload: 1.0 ms instead of 1.3 ms on a 2-core host). Every receiving process maps each
    #: sender's pool, so its resident memory grows by up to the pool's size per sender as the
    #: pool's pages cycle; that is bounded, not a leak. A message larger than the pool goes
    #: through the socket, but a pool too small for what the receivers still hold loses
    #: samples: with 4 MiB, a 10-minute simulation run lost nearly all ``lidar/scan``
    #: samples at the recorder and a fifth of the pairs. 0: no shared memory.
    shm_pool_mb: float = Field(default=16.0, ge=0)
    #: Optional Zenoh JSON5 file applied before the keys above (TLS, auth, ...).
    zenoh_config: Path | None = None
    #: Seconds between status reports of each service (rates, counters).
    status_period_s: float = Field(default=1.0, gt=0)
    #: At most one diagnostic per (topic, problem) per this many seconds.
    diagnostic_min_interval_s: float = Field(default=1.0, ge=0)


class DlfoConfig(Section):
    """Root of the configuration tree."""

    #: Master seed: each service derives its own streams from it.
    seed: int = 0
    bus: BusSection = Field(default_factory=BusSection)
    recorder: RecorderSection = Field(default_factory=RecorderSection)
    sim: SimSection = Field(default_factory=SimSection)
    collect: CollectSection = Field(default_factory=CollectSection)
    lidar_ingest: IngestSection = Field(default_factory=IngestSection)
    registration: RegistrationSection = Field(default_factory=RegistrationSection)
    learner: LearnerSection = Field(default_factory=LearnerSection)
    controller: ControllerSection = Field(default_factory=ControllerSection)
    demo: DemoSection = Field(default_factory=DemoSection)
    ros2_bridge: Ros2BridgeSection = Field(default_factory=Ros2BridgeSection)
    view: ViewSection = Field(default_factory=ViewSection)

    @model_validator(mode="after")
    def _same_correspondences(self) -> DlfoConfig:
        """The learner reads M correspondences per interval from the pairs registration
        sends: both keys must say the same M."""
        learner, registration = self.learner.correspondences, self.registration.correspondences
        if learner != registration:
            raise ValueError(f"learner.correspondences={learner} differs from registration.correspondences="
                             f"{registration}: the learner takes the M correspondences of each pair "
                             f"registration sends, so set both to the same value")
        return self


class ConfigError(ValueError):
    """A configuration file or override that is not valid; the text names the key."""


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        child = node.get(k)
        if child is None:
            child = node[k] = {}
        if not isinstance(child, dict):
            raise ConfigError(f"--set {dotted}: {k!r} is a value, not a section")
        node = child
    node[keys[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``"learner.lr=0.01"`` -> ``("learner.lr", 0.01)`` (value parsed as YAML)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"override {text!r} is not of the form section.key=value")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"override {key}: value {raw!r} is not valid YAML ({exc})") from None
    return key.strip(), value


def load_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> DlfoConfig:
    """Read a YAML file (optional), apply ``section.key=value`` overrides, validate."""
    tree: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            loaded = yaml.safe_load(p.read_text()) or {}
        except OSError as exc:
            raise ConfigError(f"cannot read config file {p}: {exc.strerror}") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"config file {p} is not valid YAML: {exc}") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {p} must hold a mapping at the top level")
        tree = loaded
    for text in overrides or []:
        key, value = parse_override(text)
        _set_path(tree, key, value)
    return validate_tree(tree)


def validate_tree(tree: dict[str, Any]) -> DlfoConfig:
    try:
        return DlfoConfig.model_validate(tree)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            loc = ".".join(str(p) for p in err["loc"])
            if err["type"] == "extra_forbidden":
                lines.append(f"unknown key '{loc}'")
            elif not loc:  # a rule across sections: its text names the keys
                lines.append(str(err.get("ctx", {}).get("error", err["msg"])))
            else:
                lines.append(f"'{loc}': {err['msg']} (got {err.get('input')!r:.60})")
        raise ConfigError("invalid configuration: " + "; ".join(lines)) from None


def dump_config(cfg: DlfoConfig) -> str:
    """The effective configuration as YAML (what ``dlfo config show`` prints)."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def overrides_from_config(cfg: DlfoConfig) -> dict[str, Any]:
    """The whole tree as a plain dict, suitable for writing a run's effective config."""
    return cfg.model_dump(mode="json")
