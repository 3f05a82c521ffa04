"""A Zenoh router as a Python process (``dlfo router``).

A zenoh-python session opened in ``router`` mode is a complete router: no separate
``zenohd`` binary is needed. One router runs per host; services connect to it.
"""

from __future__ import annotations

import json
import logging
import threading

import zenoh

from dlfo.runtime.service import install_stop_handlers, setup_logging

log = logging.getLogger("dlfo.runtime.router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def router_config(config_file: str | None, listen: list[str]) -> zenoh.Config:
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif not config_file:
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN]))
    if not config_file:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def run_router(config_file: str | None, listen: list[str]) -> int:
    setup_logging("router")
    stop = threading.Event()
    install_stop_handlers(stop)
    session = zenoh.open(router_config(config_file, listen))
    log.info("router %s listening on %s", session.zid(), ", ".join(listen) or "(config file endpoints)")
    try:
        stop.wait()
    finally:
        session.close()
    return 0
