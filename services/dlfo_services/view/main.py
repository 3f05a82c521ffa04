"""Stream the running system to Foxglove over WebSocket.

Run it::

    dlfo view                                  # ws://127.0.0.1:8765
    dlfo run view --set view.host=0.0.0.0      # the same as a service, on every interface

See :mod:`dlfo_services.view.server` for what it sends and ``deploy/foxglove/dlfo-layout.json``
for a layout that shows it.
"""

from __future__ import annotations

from dlfo.config import DlfoConfig
from dlfo.runtime.service import run_service
from dlfo_services.view.server import run_view


def main(cfg: DlfoConfig) -> int:
    code = [0]

    def body(bus, c, stop) -> None:  # type: ignore[no-untyped-def]
        code[0] = run_view(bus, c, stop)

    run_service("view", cfg, body)
    return code[0]
