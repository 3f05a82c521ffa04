"""Foxglove-readable dlfo: views of bus messages (:mod:`dlfo.liveview.convert`), used by
the recorder, and the live WebSocket view ``dlfo view`` (:mod:`dlfo.liveview.server`)."""
