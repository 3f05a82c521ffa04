"""``dlfo record`` on an unwritable path or a full disk: a clear error naming the file, and
what was written before stays recoverable."""

from __future__ import annotations

import os
import resource
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dlfo.recording import mcaplog
from dlfo.wire import codec
from dlfo.wire import messages as m
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

TRAFFIC = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from dlfo.runtime.bus import Bus
    from dlfo.config import load_config
    from dlfo.wire import messages as m, topics
    cfg = load_config(None, sys.argv[1:])
    rng = np.random.default_rng(0)
    with Bus(cfg.bus, "traffic", status=False) as bus:
        clouds, cmds = bus.publisher(topics.LIDAR_POINTS), bus.publisher(topics.CMD_WHEELS)
        time.sleep(0.8)
        for i in range(100000):
            clouds.put(m.PointCloud(points=rng.normal(size=(4000, 3)).astype("<f4"), scan_index=i))
            cmds.put(m.WheelCommand(left=float(i), right=0.0))
            time.sleep(0.02)
    """
)


def test_unwritable_path_is_a_clear_error(tmp_path, bus_sets):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the recording's folder should be")
    target = blocker / "run.mcap"
    out = subprocess.run(dlfo_argv("record", "-o", str(target), *set_args(bus_sets)), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 1
    assert str(target) in out.stderr and "cannot create the recording" in out.stderr


class _SmallDisk:
    """A 3 MiB tmpfs when this process may mount one, else a 3 MiB file-size limit
    (RLIMIT_FSIZE) on the recorder: either way its writes fail once it is full."""

    SIZE = 3 << 20

    def __init__(self, base: Path) -> None:
        self.dir = base / "small"
        self.dir.mkdir()
        self.mounted = False
        if os.geteuid() == 0 and shutil.which("mount"):
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={self.SIZE}", "tmpfs", str(self.dir)],
                               capture_output=True)
            self.mounted = r.returncode == 0

    def preexec(self):  # type: ignore[no-untyped-def]
        if self.mounted:
            return None

        def limit() -> None:
            os.setsid()
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a kill
            resource.setrlimit(resource.RLIMIT_FSIZE, (self.SIZE, self.SIZE))

        return limit

    def close(self) -> None:
        if self.mounted:
            subprocess.run(["umount", "-l", str(self.dir)], capture_output=True)


def test_full_disk_stops_with_the_path_and_keeps_what_was_flushed(tmp_path, bus_sets):
    disk = _SmallDisk(tmp_path)
    target = disk.dir / "run.mcap"
    traffic = rec = None
    try:
        preexec = disk.preexec()
        rec = subprocess.Popen(dlfo_argv("record", "-o", str(target), "--set", "recorder.flush_period_s=0.2",
                                         "--set", "recorder.compression=none", *set_args(bus_sets)),
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                               start_new_session=preexec is None, preexec_fn=preexec)
        wait_for(lambda: target.exists(), 20, what="the recording file")
        traffic = subprocess.Popen([sys.executable, "-c", TRAFFIC, *bus_sets], stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL, start_new_session=True)
        rec.wait(60)  # the disk fills within seconds; the recorder stops by itself
        err = rec.stderr.read()
    finally:
        for p in (traffic, rec):
            if p is not None:
                stop_process(p)
        copy = tmp_path / "copy.mcap"
        if target.exists():
            shutil.copy(target, copy)
        disk.close()
    assert rec.returncode == 1, err[-2000:]
    assert f"cannot write the recording {target}" in err and "--recover" in err
    fixed = tmp_path / "fixed.mcap"
    out = subprocess.run(dlfo_argv("record", "--recover", str(copy), "-o", str(fixed)), capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    key = f"dlfo/{[s for s in bus_sets if s.startswith('bus.robot_id=')][0].split('=')[1]}/cmd/wheels"
    recovered = [codec.decode(s.payload, m.WheelCommand) for s in mcaplog.iter_samples(fixed, [key])]
    assert len(recovered) >= 5  # the flushed chunks before the disk filled
    assert [c.left for c in recovered] == sorted(c.left for c in recovered)


def test_a_restarted_recorder_keeps_the_interrupted_file(tmp_path):
    path = tmp_path / "run.mcap"
    rec = mcaplog.McapRecorder(path, flush_period_s=10)
    rec.write_sample("dlfo/r/cmd/wheels", codec.encoding_for(m.WheelCommand),
                     codec.encode(m.WheelCommand(left=1.0, right=2.0)))
    rec.flush()  # as if SIGKILLed now: no footer
    kept = mcaplog.keep_interrupted(path)
    assert kept == tmp_path / "run.interrupted-1.mcap" and not path.exists()
    fixed = tmp_path / "fixed.mcap"
    stats = mcaplog.recover(kept, fixed)
    assert stats.per_key["dlfo/r/cmd/wheels"] == 1
    done = mcaplog.McapRecorder(path)
    done.close()
    assert mcaplog.keep_interrupted(path) is None and path.exists()  # a finished file is left alone
