"""The MCAP writer's per-message work: what it computes once per message type."""

from __future__ import annotations

import io

from mcap.reader import make_reader

from dlfo.recording import mcaplog
from dlfo.recording.mcaplog import McapRecorder
from dlfo.wire import codec
from dlfo.wire import messages as m


def test_a_message_types_schema_is_generated_once(monkeypatch):
    calls = []
    original = m.WheelOdometry.model_json_schema.__func__

    def counted(cls, *args, **kwargs):
        calls.append(cls)
        return original(cls, *args, **kwargs)

    mcaplog._json_schema.cache_clear()
    monkeypatch.setattr(m.WheelOdometry, "model_json_schema", classmethod(counted))
    buf = io.BytesIO()
    rec = McapRecorder(buf, time_base="sim", foxglove_views=False)
    enc = codec.encoding_for(m.WheelOdometry)
    for i in range(1, 6):
        for key in ("dlfo/r/wheels/odom", "dlfo/other/wheels/odom"):
            rec.write_sample(key, enc, codec.encode(m.WheelOdometry(stamp_ns=i, left=0.1 * i, right=0.0)))
    rec.close()
    mcaplog._json_schema.cache_clear()
    assert calls == [m.WheelOdometry]  # two channels, ten messages, one schema generation
    buf.seek(0)
    summary = make_reader(buf).get_summary()
    assert len(summary.channels) == 2 and len(summary.schemas) == 1
    assert summary.statistics.message_count == 10
