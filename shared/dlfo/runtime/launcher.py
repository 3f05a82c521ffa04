"""Start a profile of services as separate OS processes and keep them running.

A profile (``deploy/profiles/<name>.yaml``)::

    router:                      # optional: a local Zenoh router, started first
      config: deploy/zenoh/local.json5
    config: configs/sim.yaml     # optional base config (relative paths: from the cwd)
    set: [sim.clock=lockstep]    # optional overrides for every service
    services:
      - name: sim                # label used in log prefixes
        service: sim_robot       # `dlfo run sim_robot` ...
        restart: on-failure      # never | on-failure | always
        max_restarts: 10
        set: [sim.world=room]
      - name: tool
        command: [python, my_tool.py]   # ... or any command

Every child runs in its own process group, with its output prefixed by ``[name]``. A
child that exits is restarted according to its policy with exponential backoff
(``backoff_s`` doubling up to ``backoff_max_s``; the count resets after
``restart_window_s`` of healthy running). SIGINT/SIGTERM stop everything: SIGTERM to each
group, SIGKILL to what is left after ``stop_timeout_s``, so the launcher exits within
about 5 s and leaves no process behind. Children also get SIGTERM from the kernel if the
launcher itself dies (``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from dlfo.config import ConfigError, DlfoConfig, dump_config, load_config
from dlfo.runtime.netutil import wait_endpoint
from dlfo.runtime.service import die_with_parent
from dlfo.wire import codec

log = logging.getLogger("dlfo.launch")



class RouterSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    config: str | None = None
    listen: list[str] = Field(default_factory=list)


class ServiceSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    service: str | None = None
    command: list[str] | None = None
    restart: Literal["never", "on-failure", "always"] = "on-failure"
    max_restarts: int = Field(default=10, ge=0)
    backoff_s: float = Field(default=0.5, gt=0)
    backoff_max_s: float = Field(default=8.0, gt=0)
    restart_window_s: float = Field(default=30.0, gt=0)
    set: list[str] = Field(default_factory=list)
    env: dict[str, str] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _one_target(self) -> ServiceSpec:
        if (self.service is None) == (self.command is None):
            raise ValueError(f"service {self.name!r}: give exactly one of 'service' or 'command'")
        return self


class Profile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    router: RouterSpec | None = None
    config: str | None = None
    set: list[str] = Field(default_factory=list)
    services: list[ServiceSpec] = Field(default_factory=list)
    stop_timeout_s: float = Field(default=3.0, gt=0, le=4.5)


def load_profile(path: str | os.PathLike) -> Profile:
    p = Path(path)
    try:
        tree = yaml.safe_load(p.read_text()) or {}
        return Profile.model_validate(tree)
    except OSError as exc:
        raise ConfigError(f"cannot read profile {p}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"profile {p} is not valid YAML: {exc}") from None
    except ValidationError as exc:
        raise ConfigError(f"profile {p} is invalid: {codec.summarise(exc)}") from None



def _dlfo_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "dlfo.apps.cli", *args]


class Child:
    """One supervised process."""

    def __init__(self, name: str, argv: list[str], spec: ServiceSpec | None, env: dict[str, str], out: IO[str]):
        self.name, self.argv, self.spec, self.env, self.out = name, argv, spec, env, out
        self.proc: subprocess.Popen[str] | None = None
        self.restarts = 0
        self.started_at = 0.0
        self.next_start = 0.0
        self.backoff = spec.backoff_s if spec else 0.5
        self.given_up = False
        self.reaped = False

    def start(self) -> None:
        self.proc = subprocess.Popen(
            self.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=self.env,
            start_new_session=True,
            preexec_fn=die_with_parent,
        )
        self.started_at = time.monotonic()
        self.reaped = False
        threading.Thread(target=self._pump, args=(self.proc,), daemon=True).start()

    def _pump(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.out.write(f"[{self.name}] {line}")
            self.out.flush()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal_group(self, sig: int) -> None:
        if self.proc is None:
            return
        try:
            os.killpg(self.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass


class Launcher:
    """Supervises the processes of one profile (see module docstring)."""

    def __init__(self, profile: Profile, cfg: DlfoConfig, *, out: IO[str] | None = None,
                 extra_sets: list[str] | None = None) -> None:
        self.profile = profile
        self.cfg = cfg
        self.out = out or sys.stdout
        self.stop = threading.Event()
        self.children: list[Child] = []
        self._cfg_dir = tempfile.TemporaryDirectory(prefix="dlfo-launch-")
        self.config_path = Path(self._cfg_dir.name) / "effective.yaml"
        self.config_path.write_text(dump_config(cfg))
        self._extra_sets = extra_sets or []
        self.router: Child | None = None
        #: Set once every launched service has announced readiness.
        self.all_ready = threading.Event()

    def _env(self, extra: dict[str, str]) -> dict[str, str]:
        env = dict(os.environ)
        env["PYTHONUNBUFFERED"] = "1"
        env.update(extra)
        return env

    def _build(self) -> None:
        if self.profile.router is not None:
            argv = _dlfo_command("router")
            if self.profile.router.config:
                argv += ["--zenoh-config", self.profile.router.config]
            for ep in self.profile.router.listen or self._router_listen_from_bus():
                argv += ["--listen", ep]
            self.router = Child("router", argv, None, self._env({}), self.out)
        for spec in self.profile.services:
            if spec.service is not None:
                argv = _dlfo_command("run", spec.service, "--config", str(self.config_path))
                for s in spec.set:
                    argv += ["--set", s]
            else:
                argv = list(spec.command or [])
            self.children.append(Child(spec.name, argv, spec, self._env(spec.env), self.out))

    def _router_listen_from_bus(self) -> list[str]:
        return [ep for ep in self.cfg.bus.connect if ep.startswith("tcp/")][:1]

    def run(self) -> int:
        """Start everything, supervise until stopped; returns 0 on a clean stop."""
        self._build()
        if self.router is not None:
            self.router.start()
            self._wait_router()
        for child in self.children:
            child.start()
            log.info("started %s (pid %d)", child.name, child.proc.pid if child.proc else -1)
        services = [s.service for s in self.profile.services if s.service is not None]
        if services:
            threading.Thread(target=self._report_ready, args=(services,), name="ready", daemon=True).start()
        try:
            while not self.stop.wait(0.1):
                self._supervise()
                if self.children and all(c.given_up or (not c.alive() and c.spec and c.spec.restart == "never")
                                         for c in self.children):
                    log.info("every service has exited")
                    break
        finally:
            self.shutdown()
        return 0

    def _report_ready(self, services: list[str], timeout_s: float = 120.0) -> None:
        """Say when every launched service is ready (subscribed), or which ones are not."""
        from dlfo.runtime.bus import Bus
        from dlfo.runtime.introspect import wait_ready

        try:
            with Bus(self.cfg.bus, "launcher", liveliness=False, status=False, mode="client") as bus:
                wait_ready(bus, services, timeout_s=timeout_s)
            log.info("all %d services ready: %s", len(services), ", ".join(services))
            self.all_ready.set()
        except TimeoutError as exc:
            log.warning("%s", exc)
        except Exception as exc:  # noqa: BLE001 - a report, never a reason to stop supervising
            log.warning("could not check readiness: %s", exc)

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time (user + system) [s] of each running process, with its descendants (a
        learner's worker), since it started: ``{name: seconds}`` for the router and every
        service. A process that exited is left out."""
        import psutil

        out: dict[str, float] = {}
        for child in ([self.router] if self.router is not None else []) + self.children:
            if child.proc is None or child.proc.poll() is not None:
                continue
            try:
                top = psutil.Process(child.proc.pid)
                total = 0.0
                for p in [top, *top.children(recursive=True)]:
                    with contextlib.suppress(psutil.Error):
                        t = p.cpu_times()
                        total += t.user + t.system
            except psutil.Error:
                continue
            out[child.name] = total
        return out

    def _wait_router(self, timeout_s: float = 10.0) -> None:
        endpoints = self.profile.router.listen if self.profile.router else []
        endpoints = endpoints or self._router_listen_from_bus()
        deadline = time.monotonic() + timeout_s
        for ep in endpoints:
            wait_endpoint(ep, max(deadline - time.monotonic(), 0.0))

    def _supervise(self) -> None:
        now = time.monotonic()
        for child in self.children:
            if child.given_up or child.alive():
                if child.alive() and child.spec and now - child.started_at > child.spec.restart_window_s:
                    child.restarts, child.backoff = 0, child.spec.backoff_s
                continue
            if child.proc is None:
                continue
            code = child.proc.returncode
            if not child.reaped:
                # Whatever the dead service left running in its group goes with it.
                child.signal_group(signal.SIGKILL)
                child.reaped = True
            spec = child.spec
            assert spec is not None
            wants = spec.restart == "always" or (spec.restart == "on-failure" and code != 0)
            if not wants:
                if not child.given_up:
                    log.info("%s exited with %s", child.name, code)
                child.given_up = True
                continue
            if child.restarts >= spec.max_restarts:
                log.error("%s exited with %s; gave up after %d restarts", child.name, code, child.restarts)
                child.given_up = True
                continue
            if child.next_start == 0.0:
                child.next_start = now + child.backoff
                log.warning("%s exited with %s; restarting in %.1f s", child.name, code, child.backoff)
            elif now >= child.next_start:
                child.restarts += 1
                child.backoff = min(child.backoff * 2, spec.backoff_max_s)
                child.next_start = 0.0
                child.start()
                log.info("restarted %s (pid %d, restart %d)", child.name, child.proc.pid, child.restarts)

    def shutdown(self) -> None:
        """SIGTERM every group, then SIGKILL what is left after the stop timeout."""
        procs = [c for c in self.children if c.proc is not None]
        for c in procs:
            c.signal_group(signal.SIGTERM)
        deadline = time.monotonic() + self.profile.stop_timeout_s
        while time.monotonic() < deadline and any(c.alive() for c in procs):
            time.sleep(0.05)
        for c in procs:
            c.signal_group(signal.SIGKILL)
            if c.proc is not None:
                try:
                    c.proc.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    pass
        if self.router is not None and self.router.proc is not None:
            self.router.signal_group(signal.SIGTERM)
            try:
                self.router.proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                self.router.signal_group(signal.SIGKILL)
                self.router.proc.wait(timeout=1.0)
        self._cfg_dir.cleanup()


def launch(profile_path: str, config_path: str | None, overrides: list[str]) -> int:
    """Entry point of ``dlfo launch``."""
    profile = load_profile(profile_path)
    sets = list(profile.set) + list(overrides)
    cfg = load_config(config_path or profile.config, sets)
    launcher = Launcher(profile, cfg)

    def handler(signum: int, _frame: object) -> None:
        launcher.stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return launcher.run()
