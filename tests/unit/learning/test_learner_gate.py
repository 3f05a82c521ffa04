"""The learner's publication gate and minimum-data rule."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.model.data import TrajectorySet
from dlfo.wire import codec
from dlfo_services.learner.window import EncodedSnapshot, usable_trajectories
from dlfo_services.learner.worker import gate

BASE = dict(nominal=0.5, published=None, held_out=2, min_held_out=2, finite=True, stable=True)


def test_a_candidate_better_than_both_bars_is_published():
    assert gate(candidate=0.02, **BASE).accept
    assert gate(candidate=0.02, **{**BASE, "published": 0.03}).accept


def test_each_failed_condition_refuses_with_its_reason():
    cases = {
        "nominal": gate(candidate=0.6, **BASE),
        "published": gate(candidate=0.04, **{**BASE, "published": 0.03}),
        "held-out": gate(candidate=0.02, **{**BASE, "held_out": 1}),
        "diverged": gate(candidate=float("nan"), **{**BASE, "finite": False}),
        "stability": gate(candidate=0.02, **{**BASE, "stable": False}, stability_reasons=["M^-1 D too large"]),
    }
    for word, verdict in cases.items():
        assert not verdict.accept
        assert any(word in r for r in verdict.reasons), (word, verdict.reasons)


def test_margin_demands_a_relative_improvement():
    assert not gate(candidate=0.029, **{**BASE, "published": 0.03}, margin=0.05).accept
    assert gate(candidate=0.028, **{**BASE, "published": 0.03}, margin=0.05).accept


def _set(mask: np.ndarray, span: np.ndarray | None = None) -> TrajectorySet:
    D, N, P = mask.shape
    return TrajectorySet(u=np.zeros((D, N, 2)), src=np.zeros((D, N, P, 3)), dst=np.zeros((D, N, P, 3)), dt=0.05,
                         mask=mask, span=span)


def test_trajectories_whose_pairs_lag_are_left_for_later():
    mask = np.zeros((3, 10, 4), bool)
    mask[0] = True
    mask[1, :7] = True  # 70 % of intervals with pairs
    mask[2, :9] = True
    np.testing.assert_array_equal(usable_trajectories(_set(mask), 0.8), [True, False, True])


def test_pairs_over_two_intervals_cover_both():
    """A 10 Hz LiDAR under a 20 Hz loop: a pair every other interval, each spanning two."""
    mask = np.zeros((2, 10, 4), bool)
    mask[:, ::2] = True
    span = np.full((2, 10), 2)
    mask[1, 6] = False  # one lost pair: 8 of 10 intervals covered
    ts = _set(mask, span)
    np.testing.assert_array_equal(ts.covered()[1], [1, 1, 1, 1, 1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(usable_trajectories(ts, 0.9), [True, False])
    assert usable_trajectories(_set(mask), 0.9).tolist() == [False, False]  # counted one interval each


def test_the_learner_keeps_only_what_a_trajectory_can_use():
    from dlfo.wire import messages as m
    from dlfo_services.learner.window import OnlineDataset

    s = 10**9
    data = OnlineDataset(max_trajectories=2)
    for i, (t0, t1) in enumerate([(10, 15), (30, 35), (50, 55)]):
        data.add_event(m.TrajectoryEvent(stamp_ns=t0 * s, event="start", index=i, steps=100))
        data.add_event(m.TrajectoryEvent(stamp_ns=t1 * s, event="end", index=i, steps=100))
    for t in range(0, 80):  # one applied input per second, inside and outside trajectories
        data.add_applied(m.AppliedInput(stamp_ns=t * s, left=0.0, right=0.0))
    dropped = data.prune(grace_ns=10 * s)
    kept = [t // s for t in data.streams["applied"].stamps]
    # trajectory 0 is beyond max_trajectories; 29-36 and 49-56 are windows; 69-79 the grace
    assert kept == [*range(29, 37), *range(49, 57), *range(69, 80)]
    assert dropped == 80 - len(kept)


def test_the_learners_snapshot_gives_back_the_messages_it_received(tmp_path):
    """The data window is kept encoded; a round's snapshot, through the file the worker
    reads, decodes to exactly what arrived."""
    from dlfo.wire import messages as m
    from dlfo_services.learner.window import OnlineDataset

    s, rng = 10**9, np.random.default_rng(0)
    data = OnlineDataset(max_trajectories=4)
    data.add_event(m.TrajectoryEvent(stamp_ns=10 * s, event="start", index=0, steps=3))
    sent = []
    for k in range(3):
        t = (10 + k) * s
        pair = m.Correspondences(stamp_ns=t + s, src=rng.random((5, 3), np.float32), dst=rng.random((5, 3), np.float32),
                                 scan_stamps_ns=(t, t + s))
        applied = m.AppliedInput(stamp_ns=t, left=0.1 * k, right=-0.2, state_after=m.RobotState(
            stamp_ns=t + s, position=rng.random(3), orientation=np.array([1.0, 0.0, 0.0, 0.0])))
        data.add_pair(pair)
        data.add_applied(applied)
        sent.append((pair, applied))
    data.add_event(m.TrajectoryEvent(stamp_ns=13 * s, event="end", index=0, steps=3))
    assert data.new_intervals == 3
    encoded = data.snapshot()
    assert data.new_intervals == 0
    encoded.write(tmp_path / "snap.bin")
    assert (tmp_path / "snap.bin").stat().st_size > encoded.nbytes()  # the encodings and their lengths
    snap = EncodedSnapshot.read(tmp_path / "snap.bin").decode()
    assert [e.event for e in snap.events] == ["start"]
    assert len(snap.pairs) == len(snap.applied) == 3
    for (pair, applied), got_pair, got_applied in zip(sent, snap.pairs, snap.applied, strict=True):
        assert codec.roundtrip_equal(pair, got_pair) and codec.roundtrip_equal(applied, got_applied)
    # held as the wire bytes, not as decoded objects
    assert all(isinstance(b, bytes) for b in data.streams["pairs"].payloads)


def test_a_damaged_snapshot_file_is_refused(tmp_path):
    from dlfo.wire import messages as m

    snap = EncodedSnapshot({"events": [], "applied": [codec.encode(m.AppliedInput(stamp_ns=k, left=0.0, right=0.0))
                                                      for k in range(4)]})
    path = tmp_path / "snap.bin"
    snap.write(path)
    assert len(EncodedSnapshot.read(path).decode().applied) == 4
    whole = path.read_bytes()
    path.write_bytes(whole[:-3])
    with pytest.raises(ValueError, match="header says"):
        EncodedSnapshot.read(path)
    path.write_bytes(b"PK\x03\x04" + whole[4:])
    with pytest.raises(ValueError, match="not a learner snapshot"):
        EncodedSnapshot.read(path)


def test_the_worker_builds_the_round_from_the_snapshot_file(tmp_path):
    """What the service writes, the worker decodes into the data set ``build_trajectories``
    gives for the same messages, and it refuses too little data with the service's rule."""
    from dlfo.config import load_config
    from dlfo.learning.dataset import Recording, build_trajectories
    from dlfo_services.learner.rounds import RoundPolicy
    from dlfo_services.learner.worker import prepare
    from tests.integration.test_learner_data import write_synthetic_snapshot

    cfg = load_config(None, ["learner.min_train_trajectories=1", "learner.held_out=2"])
    events, applied, pairs = write_synthetic_snapshot(cfg, tmp_path / "snap.bin")
    prep = prepare(cfg, tmp_path / "snap.bin", RoundPolicy.from_config(cfg.learner), tmp_path / "d" / "round.npz")
    assert prep.ts is not None and prep.diagnostics == []
    assert prep.seen is not None and prep.seen.status() == {
        "last_round_seen_trajectories": 3, "last_round_seen_pairs": 60, "last_round_left_out": 0}
    rec = Recording()
    rec.events, rec.applied, rec.pairs = [e for e in events if e.event == "start"], applied, pairs
    expected = build_trajectories(rec, dt=0.05, m_corr=cfg.learner.correspondences)
    for name, arr in expected.arrays().items():
        if name != "normals":  # left out: the point-to-point residual does not read them
            np.testing.assert_array_equal(getattr(prep.ts, name), arr, err_msg=name)
    assert prep.ts.normals is None
    assert set(np.load(tmp_path / "d" / "round.npz").files) == set(expected.arrays())
    strict = RoundPolicy.from_config(cfg.learner.model_copy(update={"min_train_trajectories": 2}))
    refused = prepare(cfg, tmp_path / "snap.bin", strict)
    assert refused.ts is None and [d.code for d in refused.diagnostics] == ["not_enough_data"]
    assert "3 of 3 complete trajectories" in refused.diagnostics[0].detail
    assert "4 needed" in refused.diagnostics[0].detail


def test_the_window_keeps_the_bytes_a_message_came_in():
    """Given the bytes a message was decoded from, the window keeps those (no second
    encoding); without them it encodes the message itself."""
    from dlfo.wire import messages as m
    from dlfo_services.learner.window import OnlineDataset

    data = OnlineDataset(max_trajectories=2)
    msg = m.WheelCommand(stamp_ns=5, left=0.25, right=-0.5)
    received = codec.encode(msg)
    data.add_command(msg, received)
    data.add_command(msg)
    kept = data.streams["commands"].payloads
    assert kept[0] is received
    assert kept[1] is not received and kept[1] == received
