"""The ``dlfo`` command line.

Every command takes ``--config FILE`` and repeated ``--set section.key=value``.
Services are started by name (``dlfo run sim_robot``); the CLI imports a service module
only when asked to run it.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import sys
from collections.abc import Callable, Iterator
from typing import Any

from dlfo.config import ConfigError, DlfoConfig, dump_config, load_config

#: Services started by ``dlfo run <name>``: name -> module exposing ``main(cfg) -> int``.
SERVICES: dict[str, str] = {
    "recorder": "dlfo_services.recorder.main",
    "sim_robot": "dlfo_services.sim_robot.main",
    "lidar_ingest": "dlfo_services.lidar_ingest.main",
    "registration": "dlfo_services.registration.main",
    "learner": "dlfo_services.learner.main",
    "controller": "dlfo_services.controller.main",
    "view": "dlfo_services.view.main",
    "ros2_bridge": "dlfo_services.ros2_bridge.main",
}

#: Benchmarks of ``dlfo bench <name>``: name -> module exposing ``run_bench(**kw) -> dict``.
BENCHES: dict[str, str] = {
    "bus": "dlfo.apps.bench_bus",
    "sim": "dlfo.sim.bench",
    "registration": "dlfo.registration.bench",
    "skew": "dlfo.registration.bench_skew",
    "learner": "dlfo.model.bench",
    "controller": "dlfo.apps.bench_system:run_controller_bench",
    "e2e": "dlfo.apps.bench_system:run_e2e_bench",
    "demo": "dlfo.apps.bench_demo",
    "adapt": "dlfo.apps.bench_adapt",
    "record": "dlfo.apps.bench_record",
    "ros2": "dlfo_services.ros2_bridge.bench",
    "faults": "dlfo.apps.bench_faults",
    "soak": "dlfo.apps.bench_faults:run_soak",
}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="YAML configuration file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one configuration key, e.g. --set learner.lr=0.01 (repeatable)")


def _cfg(args: argparse.Namespace) -> DlfoConfig:
    return load_config(args.config, args.overrides)


def _available(mapping: dict[str, str], name: str, what: str) -> Any:
    if name not in mapping:
        known = BENCHES if what == "benchmark" else mapping
        raise SystemExit(f"dlfo: unknown {what} {name!r}; choose from: {', '.join(sorted(known))}")
    try:
        return importlib.import_module(mapping[name])
    except ModuleNotFoundError as exc:
        raise SystemExit(f"dlfo: {what} {name!r} is not available in this installation ({exc.name})") from None


# -- commands -------------------------------------------------------------------------


def cmd_config(args: argparse.Namespace) -> int:
    print(dump_config(_cfg(args)), end="")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _cfg(args)
    module = _available(SERVICES, args.service, "service")
    return int(module.main(cfg) or 0)


def cmd_launch(args: argparse.Namespace) -> int:
    from dlfo.runtime.launcher import launch
    from dlfo.runtime.service import setup_logging

    setup_logging("launch")
    return launch(args.profile, args.config, args.overrides)


def cmd_router(args: argparse.Namespace) -> int:
    from dlfo.runtime.router import run_router

    return run_router(args.config, args.listen)


def cmd_acl(args: argparse.Namespace) -> int:
    from dlfo.runtime.acl import cli_acl

    return cli_acl(args)


@contextlib.contextmanager
def _mcap_input(path: str, hint: str = "") -> Iterator[None]:
    """An input file that the mcap reader refuses, as one line naming it."""
    from mcap.exceptions import McapError

    try:
        yield
    except McapError as exc:
        raise SystemExit(f"dlfo: {path}: not a readable MCAP file ({exc}){hint}") from None


def cmd_record(args: argparse.Namespace) -> int:
    from dlfo.recording import mcaplog

    if args.recover:
        if not args.output:
            raise SystemExit("dlfo record --recover IN needs -o OUT")
        with _mcap_input(args.recover):
            stats = mcaplog.recover(args.recover, args.output)
        print(f"recovered {stats.messages} messages ({stats.bytes} bytes) into {args.output}")
        for key, n in sorted(stats.per_key.items()):
            print(f"  {n:8d}  {key}")
        return 0
    overrides = list(args.overrides)
    if args.output:
        overrides.append(f"recorder.output={args.output}")
    if args.topics:
        overrides.append("recorder.topics=" + json.dumps(args.topics))
    cfg = load_config(args.config, overrides)
    from dlfo_services.recorder.main import main as recorder_main

    return recorder_main(cfg, duration_s=args.duration)


def cmd_view(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    if args.host is not None:
        overrides.append(f"view.host={args.host}")
    if args.port is not None:
        overrides.append(f"view.port={args.port}")
    cfg = load_config(args.config, overrides)
    from dlfo_services.view.main import main as view_main

    return view_main(cfg)


def cmd_replay(args: argparse.Namespace) -> int:
    from dlfo.recording.mcaplog import RECOVER_HINT
    from dlfo.recording.replay import replay

    with _mcap_input(args.file, f"; {RECOVER_HINT}"):
        return replay(_cfg(args), args.file, speed=args.speed, loop=args.loop)


def cmd_topics(args: argparse.Namespace) -> int:
    from dlfo.runtime import introspect

    return introspect.topics(_cfg(args), args.duration)


def cmd_echo(args: argparse.Namespace) -> int:
    from dlfo.runtime import introspect

    return introspect.echo(_cfg(args), args.topic, count=args.count, duration_s=args.duration)


def cmd_hz(args: argparse.Namespace) -> int:
    from dlfo.runtime import introspect

    return introspect.hz(_cfg(args), args.topic, duration_s=args.duration)


def cmd_control(args: argparse.Namespace) -> int:
    from dlfo.apps.control import run_control

    return run_control(_cfg(args), args.action, args.values, timeout_s=args.timeout)


def cmd_status(args: argparse.Namespace) -> int:
    from dlfo.runtime import introspect

    return introspect.status(_cfg(args), args.duration)


def cmd_bench(args: argparse.Namespace) -> int:
    target = BENCHES.get(args.name, "")
    module_name, _, func = target.partition(":")
    module = _available({args.name: module_name} if target else {}, args.name, "benchmark")
    kwargs: dict[str, Any] = {}
    for item in args.param:
        key, _, value = item.partition("=")
        try:
            kwargs[key] = json.loads(value) if value else True
        except json.JSONDecodeError:
            raise SystemExit(f"dlfo bench: --param {item}: the value must be JSON (e.g. {key}=100, "
                             f"{key}=true, {key}='\"text\"')") from None
    if args.name in ("demo", "adapt"):
        kwargs.update(load=args.load, keep=args.keep, overrides=args.overrides, config=args.config)
        if args.runs is not None:
            kwargs["runs"] = args.runs
    elif (args.runs, args.load, args.keep) != (None, 0, False):
        raise SystemExit("dlfo: --runs, --load and --keep are options of 'dlfo bench demo' and 'dlfo bench adapt'")
    elif args.name == "ros2":
        kwargs["overrides"] = args.overrides  # the bridge's settings under test
    if args.minutes is not None:
        if args.name != "soak":
            raise SystemExit("dlfo: --minutes is an option of 'dlfo bench soak'")
        kwargs["minutes"] = args.minutes
    result = getattr(module, func or "run_bench")(**kwargs)
    if not args.json:
        for key, value in result.items():
            print(f"{key:32s} {value}")
    print(json.dumps(result, sort_keys=False))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from dlfo.apps.demo import run_demo

    return run_demo(_cfg(args), args)


def _extension(module: str, attr: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            raise SystemExit(f"dlfo: this command is not available in this installation ({exc.name})") from None
        return int(getattr(mod, attr)(_cfg(args), args) or 0)

    return run


# -- parser ---------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dlfo", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("config", help="configuration tools")
    p.add_argument("action", choices=["show"])
    _common(p)
    p.set_defaults(func=cmd_config)

    p = sub.add_parser("run", help="run one service in the foreground")
    p.add_argument("service", help=", ".join(SERVICES))
    _common(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("launch", help="start a profile of services as processes")
    p.add_argument("profile", help="deploy/profiles/<name>.yaml")
    _common(p)
    p.set_defaults(func=cmd_launch)

    p = sub.add_parser("router", help="run a Zenoh router")
    p.add_argument("--config", "--zenoh-config", dest="config", metavar="FILE.json5",
                   help="Zenoh router configuration (deploy/zenoh/<host>.json5)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="extra listen endpoint, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("acl", help="the routers' access-control lists, generated from the service graph")
    p.add_argument("action", choices=["generate", "table"])
    p.add_argument("--out", default="deploy/zenoh", help="output folder (default deploy/zenoh)")
    p.add_argument("--check", action="store_true", help="only compare; exit 1 when a file differs")
    p.set_defaults(func=cmd_acl)

    p = sub.add_parser("record", help="record the bus to MCAP (or recover a damaged file)")
    p.add_argument("topics", nargs="*", help="key expressions (default: dlfo/**)")
    p.add_argument("-o", "--output", help="output .mcap file")
    p.add_argument("--recover", metavar="IN.mcap", help="rewrite a damaged recording into -o OUT")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    _common(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("view", help="stream the running system to Foxglove (WebSocket, port 8765)")
    p.add_argument("--host", default=None, help="interface to listen on (default view.host, 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port (default view.port, 8765; 0: any free port)")
    _common(p)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("replay", help="republish a recording with its original timing")
    p.add_argument("file")
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--loop", action="store_true")
    _common(p)
    p.set_defaults(func=cmd_replay)

    for name, func, helptext in (
        ("topics", cmd_topics, "list the topics seen on the bus"),
        ("status", cmd_status, "list the live services and their message rates"),
    ):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("--duration", type=float, default=1.5, help="listen this long [s]")
        _common(p)
        p.set_defaults(func=func)

    p = sub.add_parser("echo", help="print the messages of one topic")
    p.add_argument("topic", help="topic name (cmd/wheels) or full key")
    p.add_argument("--count", type=int, default=0, help="stop after this many messages")
    p.add_argument("--duration", type=float, default=None)
    _common(p)
    p.set_defaults(func=cmd_echo)

    p = sub.add_parser("control", help="send the controller a goal, activate, deactivate or select a model",
                       description=__import__("dlfo.apps.control", fromlist=["x"]).__doc__.splitlines()[0])
    p.add_argument("action", choices=("goal", "activate", "deactivate", "select"))
    p.add_argument("values", nargs="*", help="goal: x [m] y [m] yaw [deg]; select: latest, nominal, oracle or a file")
    p.add_argument("--timeout", type=float, default=10.0, help="wait this long for the controller [s]")
    _common(p)
    p.set_defaults(func=cmd_control)

    p = sub.add_parser("hz", help="print the message rate of one topic")
    p.add_argument("topic")
    p.add_argument("--duration", type=float, default=None)
    _common(p)
    p.set_defaults(func=cmd_hz)

    p = sub.add_parser("bench", help="run a benchmark; the last stdout line is one JSON object")
    p.add_argument("name", help=", ".join(BENCHES))
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    p.add_argument("--param", action="append", default=[], metavar="KEY=JSON", help="benchmark argument")
    p.add_argument("--runs", type=int, default=None, help="demo: number of runs, seeds 0..N-1 (default 3)")
    p.add_argument("--load", type=int, default=0, metavar="K", help="demo: K busy-loop processes beside the runs")
    p.add_argument("--keep", action="store_true", help="demo: keep each run's run.mcap")
    p.add_argument("--minutes", type=float, default=None, help="soak: how long to run the sim profile")
    _common(p)
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", help="run the whole pipeline in simulation")
    p.add_argument("--paper", action="store_true", help="the paper's data sizes and iterations")
    p.add_argument("--scenario", choices=["default", "payload-change"], default="default",
                   help="payload-change: a payload is added after the first evaluation, then learned again")
    p.add_argument("--robot", choices=["sim", "ros2"], default="sim",
                   help="sim: the simulator on the bus; ros2: a stand-in Jackal on ROS 2 behind the ROS 2 bridge")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--record-clouds", action="store_true",
                   help="keep raw LiDAR sweeps and every scan in run.mcap during the evaluation too")
    _common(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("collect", help="drive the robot with exciting inputs and record")
    p.add_argument("-o", "--output", default=None, help="output .mcap file (default out/collect.mcap)")
    p.add_argument("--paper", action="store_true", help="the paper's number and length of trajectories")
    _common(p)
    p.set_defaults(func=_extension("dlfo.apps.collect", "cli_collect"))

    p = sub.add_parser("teleop", help="drive the robot from the keyboard or a gamepad")
    _common(p)
    p.set_defaults(func=_extension("dlfo.apps.teleop", "cli_teleop"))

    p = sub.add_parser("train", help="train a model from recorded logs")
    p.add_argument("--mcap", nargs="*", default=[], metavar="FILE",
                   help="dlfo recordings, or ROS 2 bags with learner.ros2_cloud_topic set")
    p.add_argument("-o", "--output", default=None, help="output folder (default out/train)")
    p.add_argument("--paper", action="store_true", help="the paper's number of training iterations")
    _common(p)
    p.set_defaults(func=_extension("dlfo.learning.train", "cli_train"))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"dlfo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        from dlfo.wire.topics import UnknownTopicError

        if isinstance(exc, UnknownTopicError):  # dlfo echo/hz of a name dlfo does not define
            print(f"dlfo: {exc.args[0]}", file=sys.stderr)
            return 2
        if isinstance(exc, OSError) and exc.filename:  # a file named on the command line or in the config
            logging.getLogger("dlfo").debug("stopped on", exc_info=True)
            print(f"dlfo: {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
            return 2
        if type(exc).__name__ != "ZError":
            raise
        # Zenoh's own error: most often no router where bus.connect points.
        print(f"dlfo: the bus is not reachable: {str(exc).split(' at ')[0]}; is a router running "
              "where bus.connect points?", file=sys.stderr)
        return 3


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO)
    sys.exit(main())
