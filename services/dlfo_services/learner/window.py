"""The learner's data window: the messages it trains on, held as their wire encoding (the
bytes they came in from the bus).

The service keeps the window (:class:`OnlineDataset`) and, for each round, hands the part a
round uses (:class:`EncodedSnapshot`) to its training worker as a file of encodings. The
worker decodes it and builds the data set; the service never holds the decoded window. A
decoded message costs about three times its encoding (the pydantic object, its arrays'
headers and the payload they view): ``Correspondences`` with 40 pairs 4.75 KB against
1.99 KB, ``AppliedInput`` 2.06 against 0.68 KB, ``RobotState`` 1.27 against 0.38 KB.

This module imports no bus and no torch: the worker process reads snapshots with it.
"""

from __future__ import annotations

import dataclasses
import json
import struct
import threading
import time
from pathlib import Path

import numpy as np

from dlfo.learning.dataset import STAMP_TOLERANCE, Recording, TrajectorySet, splits_run
from dlfo.wire import codec
from dlfo.wire import messages as m

#: Messages of each kind kept before old ones (outside the data window) are trimmed.
TRIM_AT = 20000
#: The streams of messages the learner keeps, by their :class:`Recording` field.
STREAMS = ("pairs", "commands", "truth", "applied")

#: Indices of the closed-loop trajectories of an adaptation round start here (apart from
#: the ``collect/events`` indices).
ADAPT_INDEX0 = 1_000_000
_MAGIC = b"DLFOWIN1"
_HEAD = struct.Struct("<8sQ")  # magic, header length


class EncodedStream:
    """Messages of one kind, kept as their wire encoding (:func:`dlfo.wire.codec.encode`)
    with their stamps, in arrival order."""

    __slots__ = ("payloads", "stamps")

    def __init__(self) -> None:
        self.stamps: list[int] = []  # [ns]
        self.payloads: list[bytes] = []

    def __len__(self) -> int:
        return len(self.stamps)

    def append(self, msg: m.Message, encoded: bytes | None = None) -> None:
        """Keep ``msg``: ``encoded``, the bytes it was decoded from (as received from the
        bus), or else its encoding."""
        self.stamps.append(msg.stamp_ns)
        self.payloads.append(codec.encode(msg) if encoded is None else encoded)

    def newest(self) -> int | None:
        """The stamp of the message that arrived last [ns]."""
        return self.stamps[-1] if self.stamps else None

    def keep(self, mask: np.ndarray) -> int:
        """Keep the messages where ``mask`` (len(self),) is True; returns how many went."""
        self.stamps = [t for t, k in zip(self.stamps, mask, strict=True) if k]
        self.payloads = [b for b, k in zip(self.payloads, mask, strict=True) if k]
        return int((~mask).sum())

    def stamps_array(self) -> np.ndarray:
        return np.fromiter(self.stamps, np.int64, len(self.stamps))


@dataclasses.dataclass
class EncodedSnapshot:
    """The messages of one round, encoded: ``payloads`` maps ``"events"`` and each of
    :data:`STREAMS` to wire encodings (events: the start events of the round's complete
    trajectories; streams: every message from 1 s before the first of them)."""

    payloads: dict[str, list[bytes]]

    def __len__(self) -> int:
        return sum(len(v) for v in self.payloads.values())

    def nbytes(self) -> int:
        return sum(len(b) for v in self.payloads.values() for b in v)

    def write(self, path: Path) -> None:
        """Write to ``path``: magic, a JSON header (stream names and counts), one int64
        length per message, then the encodings back to back. No large buffer is built."""
        names = list(self.payloads)
        header = json.dumps({"streams": {n: len(self.payloads[n]) for n in names}}).encode()
        with open(path, "wb") as f:
            f.write(_HEAD.pack(_MAGIC, len(header)))
            f.write(header)
            for n in names:
                f.write(np.fromiter((len(b) for b in self.payloads[n]), "<i8", len(self.payloads[n])).tobytes())
            for n in names:
                for b in self.payloads[n]:
                    f.write(b)

    @classmethod
    def read(cls, path: Path) -> EncodedSnapshot:
        """Read a file :meth:`write` wrote; raises ValueError when it is not one or is cut short.
        The encodings are views of one buffer holding the file."""
        data = memoryview(Path(path).read_bytes())
        if len(data) < _HEAD.size:
            raise ValueError(f"{path}: {len(data)} bytes, not a learner snapshot")
        magic, hlen = _HEAD.unpack_from(data)
        if magic != _MAGIC:
            raise ValueError(f"{path}: not a learner snapshot (magic {bytes(magic)!r})")
        pos = _HEAD.size + hlen
        counts = json.loads(bytes(data[_HEAD.size:pos]))["streams"]
        lengths = {}
        for n, k in counts.items():
            lengths[n] = np.frombuffer(data, "<i8", k, pos)
            pos += 8 * k
        total = pos + sum(int(v.sum()) for v in lengths.values())
        if total != len(data):
            raise ValueError(f"{path}: {len(data)} bytes where the header says {total}")
        payloads: dict[str, list[bytes]] = {}
        for n, lens in lengths.items():
            ends = pos + np.cumsum(lens)
            starts = ends - lens
            payloads[n] = [data[a:b] for a, b in zip(starts.tolist(), ends.tolist(), strict=True)]
            pos = int(ends[-1]) if lens.size else pos
        return cls(payloads)

    def decode(self) -> Recording:
        """The messages as a :class:`Recording`, sorted by stamp."""
        rec = Recording()
        for name, items in self.payloads.items():
            setattr(rec, name, [codec.decode(b) for b in items])
        rec.sort()
        return rec


class OnlineDataset:
    """Thread-safe buffers of the messages the learner trains on: trajectory events as
    messages, everything else encoded (:class:`EncodedStream`)."""

    def __init__(self, max_trajectories: int) -> None:
        self.events: list[m.TrajectoryEvent] = []
        self.streams = {name: EncodedStream() for name in STREAMS}
        self.max_trajectories = max_trajectories
        self.new_intervals = 0
        self.last_pair_t = 0.0
        self._event_ids: set[tuple[str, int, int]] = set()
        self.lock = threading.Lock()
        #: adaptation (:meth:`begin_adaptation`): the change's start [ns], the closed-loop
        #: trajectories' length [intervals] and interval [s], and how many of them the last
        #: adaptation round had
        self.adapt_since_ns: int | None = None
        self.adapt_steps = 0
        self.adapt_dt_s = 0.0
        self.adapt_used = 0
        self.adapt_max = 24
        #: (scan n, scan n+1) stamps [ns] of the pairs since the change, in arrival order
        self.adapt_pairs: list[tuple[int, int]] = []
        self._adapt_starts: tuple[tuple[int, int, tuple[int, int]] | None, list[int]] = (None, [])

    def add_pair(self, p: m.Correspondences, encoded: bytes | None = None) -> None:
        with self.lock:
            self.streams["pairs"].append(p, encoded)
            if self.adapt_since_ns is not None and p.scan_stamps_ns[0] >= self.adapt_since_ns:
                self.adapt_pairs.append((int(p.scan_stamps_ns[0]), int(p.scan_stamps_ns[1])))
                excess = len(self.adapt_pairs) - 4 * self.adapt_max * max(self.adapt_steps, 1)
                if excess > 0:  # far more than the window can use (4 pairs per interval at most)
                    del self.adapt_pairs[:excess]
            last = self.events[-1] if self.events else None
            if last is None or last.event == "start" or p.scan_stamps_ns[0] <= last.stamp_ns:
                # inside a trajectory (or no trajectory marks at all, as on a real robot)
                self.new_intervals += 1
                self.last_pair_t = time.monotonic()

    def add_command(self, c: m.WheelCommand, encoded: bytes | None = None) -> None:
        with self.lock:
            self.streams["commands"].append(c, encoded)

    def add_applied(self, a: m.AppliedInput, encoded: bytes | None = None) -> None:
        with self.lock:
            self.streams["applied"].append(a, encoded)

    def add_event(self, e: m.TrajectoryEvent) -> None:
        with self.lock:
            ident = (e.event, e.index, e.stamp_ns)
            if ident not in self._event_ids:  # recovered or replayed twice
                self._event_ids.add(ident)
                self.events.append(e)

    def add_truth(self, s: m.RobotState, encoded: bytes | None = None) -> None:
        with self.lock:
            self.streams["truth"].append(s, encoded)

    def begin_adaptation(self, since_ns: int, steps: int, dt_s: float, max_trajectories: int = 24) -> None:
        """From now on train on closed-loop driving since ``since_ns`` [ns] (the reported
        start of a change of the robot's dynamics), cut into trajectories of ``steps``
        intervals of ``dt_s`` [s], the newest ``max_trajectories`` kept; a later change starts
        again from its own start. The pairs that arrived since the change are taken from the
        window."""
        with self.lock:
            self.adapt_since_ns, self.adapt_steps, self.adapt_dt_s = int(since_ns), int(steps), float(dt_s)
            self.adapt_max = int(max_trajectories)
            self.adapt_used = 0
            pairs = self.streams["pairs"]
            self.adapt_pairs = []
            for t, b in zip(pairs.stamps, pairs.payloads, strict=True):
                if t >= since_ns:
                    c = codec.decode(b, m.Correspondences)
                    if c.scan_stamps_ns[0] >= since_ns:
                        self.adapt_pairs.append((int(c.scan_stamps_ns[0]), int(c.scan_stamps_ns[1])))

    def adaptation_starts(self) -> list[int]:
        """Start stamps [ns] of the complete closed-loop trajectories since the change (none
        before :meth:`begin_adaptation`). The registered pairs since the change form chains
        (each pair's scan n is the previous pair's scan n+1; a LiDAR slower than the control
        loop, or scans skipped by a busy registration, give pairs over several intervals);
        a chain breaks where the registration restarted or paused for more than
        :func:`~dlfo.learning.dataset.splits_run` allows. Each chain is cut into whole
        trajectories of ``adapt_steps`` intervals, each starting at a pair's scan n. Call
        with the lock held."""
        if self.adapt_since_ns is None or not self.adapt_pairs:
            return []
        key = (self.adapt_since_ns, len(self.adapt_pairs), self.adapt_pairs[-1])
        if self._adapt_starts[0] == key:  # asked every round decision; pairs only ever arrive
            return list(self._adapt_starts[1])
        tol = int(STAMP_TOLERANCE * self.adapt_dt_s * 1e9)
        length = int(round(self.adapt_steps * self.adapt_dt_s * 1e9))
        out: list[int] = []
        seg_start: int | None = None
        prev_end: int | None = None
        for a, b in sorted(set(self.adapt_pairs)):
            if prev_end is None or abs(a - prev_end) > tol:  # a new chain
                seg_start = a
            prev_end = b
            if splits_run((b - a) / 1e9, 4 * self.adapt_dt_s):  # a pause inside the pair: after it
                seg_start = b
            elif b - seg_start >= length:
                out.append(seg_start)
                seg_start = b  # the next trajectory starts at this pair's scan n+1
        self._adapt_starts = (key, out)
        return list(out)

    def adaptation_counts(self) -> tuple[int, int]:
        """(complete closed-loop trajectories since the change, how many of them are new
        since the last adaptation round)."""
        with self.lock:
            n = len(self.adaptation_starts())
            return n, n - self.adapt_used

    def adaptation_snapshot(self) -> EncodedSnapshot:
        """The newest ``max_trajectories`` closed-loop trajectories since the change, as
        start events (x0 from the true state at the start where the robot publishes one,
        else unknown), with every message from 1 s before the first of them."""
        with self.lock:
            starts = self.adaptation_starts()
            self.adapt_used = len(starts)
            starts = starts[-self.adapt_max:]
            truth = self.streams["truth"]
            t_truth = truth.stamps_array()
            tol = int(STAMP_TOLERANCE * self.adapt_dt_s * 1e9)
            events = []
            for i, t0 in enumerate(starts):
                j = int(np.searchsorted(t_truth, t0))
                near = [k for k in (j - 1, j) if 0 <= k < t_truth.size and abs(int(t_truth[k]) - t0) <= tol]
                x0 = codec.decode(truth.payloads[near[0]], m.RobotState) if near else None
                events.append(m.TrajectoryEvent(stamp_ns=t0, event="start", index=ADAPT_INDEX0 + i,
                                                steps=self.adapt_steps, dt_s=self.adapt_dt_s, initial_state=x0))
            t_min = max(starts[0] - 10**9, 0) if starts else 0
            payloads = {name: [b for t, b in zip(st.stamps, st.payloads, strict=True) if t >= t_min]
                        for name, st in self.streams.items()}
            self.new_intervals = 0
        return EncodedSnapshot({"events": [codec.encode(e) for e in events], **payloads})

    def ends(self) -> int:
        with self.lock:
            return sum(1 for e in self.events if e.event == "end")

    def snapshot(self) -> EncodedSnapshot:
        """Complete trajectories only (those with an end event), the newest
        ``max_trajectories``, with every message from 1 s before the first of them. The
        encodings are shared with the window, not copied."""
        with self.lock:
            ends = {e.index for e in self.events if e.event == "end"}
            starts = [e for e in self.events if e.event == "start" and e.index in ends]
            starts = starts[-self.max_trajectories:]
            first = starts[0] if starts else None
            t0 = first.initial_state.stamp_ns if first is not None and first.initial_state is not None else (
                first.stamp_ns if first is not None else 0)
            t_min = max(t0 - 10**9, 0)
            payloads = {name: [b for t, b in zip(st.stamps, st.payloads, strict=True) if t >= t_min]
                        for name, st in self.streams.items()}
            self.new_intervals = 0
            self._trim(t_min)
        return EncodedSnapshot({"events": [codec.encode(e) for e in starts], **payloads})

    def prune(self, grace_ns: int = 10 * 10**9) -> int:
        """Drop messages that no trajectory the learner keeps can use: outside every
        window [start - 1 s, end + 1 s] of the newest ``max_trajectories`` trajectories and
        older than ``grace_ns`` before the newest message (a late start event can still
        claim what came after it). Returns how many were dropped. Keeps memory bounded
        while the robot drives without collecting (tracking, teleop)."""
        margin = 10**9
        with self.lock:
            newest = max((t for st in self.streams.values() if (t := st.newest()) is not None), default=0)
            horizon = newest - grace_ns
            if self.adapt_since_ns is not None:
                # closed-loop driving since the change, up to the window's size behind the newest
                # pair (pairs come later than the inputs and states of their interval)
                span = int(self.adapt_max * self.adapt_steps * self.adapt_dt_s * 1e9)
                newest_pair = self.streams["pairs"].newest() or newest
                horizon = min(horizon, max(self.adapt_since_ns, newest_pair - span) - margin)
            starts = [e for e in self.events if e.event == "start"][-self.max_trajectories:]
            ends = {e.index: e.stamp_ns for e in self.events if e.event == "end"}
            lo = np.array([(e.initial_state.stamp_ns if e.initial_state is not None else e.stamp_ns) - margin
                           for e in starts], np.int64)
            hi = np.array([ends.get(e.index, 2**62) + margin for e in starts], np.int64)
            order = np.argsort(lo)
            lo, hi = lo[order], np.maximum.accumulate(hi[order]) if hi.size else hi
            dropped = 0
            for st in self.streams.values():
                if not len(st):
                    continue
                t = st.stamps_array()
                i = np.searchsorted(lo, t, side="right") - 1  # the last window starting before t
                inside = (i >= 0) & (t <= hi[np.maximum(i, 0)]) if lo.size else np.zeros(t.size, bool)
                keep = inside | (t >= horizon)
                if not keep.all():
                    dropped += st.keep(keep)
            return dropped

    def _trim(self, t_min: int) -> None:
        for st in self.streams.values():
            if len(st) > TRIM_AT:
                st.keep(st.stamps_array() >= t_min)


def usable_trajectories(ts: TrajectorySet, min_pair_fraction: float) -> np.ndarray:
    """(D,) bool: trajectories with enough intervals holding correspondences."""
    return ts.covered().mean(axis=1) >= min_pair_fraction
