"""The hot-swap state machine (:mod:`dlfo.control.hotswap`) on scripted event sequences:
stand-in models and scripted guard verdicts, no bus, no predictions."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from dlfo.control.guard import Verdict
from dlfo.control.hotswap import (
    FALLBACK_DEPTH,
    Check,
    Diagnostic,
    Evaluation,
    HotSwap,
    Info,
    Judgement,
    LoadedModel,
    Phase,
    evaluate,
)
from dlfo.control.params import GuardParams

KEY = "model/weights"


def model(version: int) -> LoadedModel:
    return LoadedModel(SimpleNamespace(version=f"v{version}" if version >= 0 else "nominal"), version)


def swap(**kw) -> HotSwap:
    params = GuardParams(**kw.pop("params", {}))
    return HotSwap(model(-1), model(-1), params, follow_pushes=kw.pop("follow_pushes", True),
                   active=kw.pop("active", True), key=KEY)


def verdict(decision: str, error_m: float | None = 0.01, detail: str = "scripted") -> Evaluation:
    return Evaluation(Verdict(decision, error_m, 0.01, 10, 20, detail))


def infos(actions) -> dict:
    out: dict = {}
    for a in actions:
        if isinstance(a, Info):
            out.update(a.fields)
    return out


def diags(actions) -> list[Diagnostic]:
    return [a for a in actions if isinstance(a, Diagnostic)]


def take(s: HotSwap, loaded: LoadedModel, intervals: int = 1) -> None:
    """Push ``loaded``, judge it good on a full window, and drive it from the next tick."""
    req = s.pushed(loaded, intervals)
    assert isinstance(req, Judgement) and req.candidate is loaded
    s.resolve(req, verdict("accept"))
    assert s.take_pending() is loaded


def ticks_until_check(s: HotSwap, intervals: int) -> Judgement | Check | None:
    req = None
    for k in range(s.params.check_every_ticks):
        req = s.guard_pass(intervals + k)
        if req is not None:
            return req
    return req


class FakeGuard:
    """Answers compare / check with scripted verdicts, recording the calls."""

    def __init__(self, compare=None, check=(), fail=False):
        self.calls: list[tuple] = []
        self._compare, self._check, self.fail = compare, list(check), fail

    def compare(self, candidate, current):
        self.calls.append(("compare", candidate.version, current.version))
        if self.fail:
            raise RuntimeError("no prediction")
        return self._compare

    def check(self, driving, fallback, early=False):
        self.calls.append(("check", driving.version, fallback.version, early))
        if self.fail:
            raise RuntimeError("no prediction")
        return self._check.pop(0)


# -- take / refuse / wait --------------------------------------------------------------------
def test_a_push_judged_good_is_taken_at_the_next_tick_and_proven():
    s = swap()
    first = s.current
    v1 = model(1)
    req = s.pushed(v1, intervals=5)
    assert s.phase is Phase.CANDIDATE
    assert req.against is first and req.verdict is None  # needs a prediction
    actions = s.resolve(req, verdict("accept"))
    assert infos(actions) == {"model_candidate": "", "model_accepted": "v1"} and not diags(actions)
    assert s.phase is Phase.PENDING and s.current is first and s.pending is v1 and s.latest is v1
    assert s.take_pending() is v1
    assert s.current is v1 and s.fallbacks == [first] and s.phase is Phase.STEADY
    assert s.take_pending() is None  # nothing more to swap


def test_a_push_judged_worse_is_refused_for_good():
    s = swap()
    take(s, model(1))
    v2 = model(2)
    actions = s.resolve(s.pushed(v2, 3), verdict("refuse", 0.3, "error above the bound"))
    assert infos(actions) == {"model_candidate": "", "model_refused": "v2"}
    (d,) = diags(actions)
    assert d.code == "model_refused" and d.key == f"{KEY}/v2" and d.level == "error"
    assert d.detail == "weights v2 not taken, v1 kept: error above the bound"
    assert s.current.version == 1 and s.pending is None and s.candidate is None and 2 in s.refused
    (again,) = s.admit(2)
    assert again.code == "model_not_newer" and "not newer than v2" in again.detail
    assert s.admit(3) == ()


def test_a_candidate_waits_for_data_and_is_judged_again_only_on_new_data():
    s = swap()
    v1 = model(1)
    actions = s.resolve(s.pushed(v1, 4), verdict("wait", None))
    assert infos(actions) == {"model_candidate": "v1"} and s.phase is Phase.CANDIDATE
    assert all(s.guard_pass(4) is None for _ in range(3 * s.params.check_every_ticks))  # no new intervals
    req = ticks_until_check(s, 5)
    assert isinstance(req, Judgement) and req.candidate is v1
    s.resolve(req, verdict("accept"))
    assert s.pending is v1


def test_a_newer_push_replaces_the_waiting_candidate_and_a_verdict_on_the_old_one_is_dropped():
    s = swap()
    v1, v2 = model(1), model(2)
    old = s.pushed(v1, 1)
    new = s.pushed(v2, 1)
    assert s.resolve(old, verdict("accept")) == ()
    assert s.pending is None and s.candidate is v2
    s.resolve(new, verdict("accept"))
    assert s.pending is v2 and 1 not in s.refused


def test_a_refusal_against_a_model_no_longer_next_to_drive_is_dropped():
    s = swap()
    req = s.pushed(model(1), 1)
    s.select(model(-1))  # the operator picks another model while the candidate is judged ...
    s.select(None)       # ... and follows pushes again: the candidate was kept as latest
    assert s.resolve(req, verdict("refuse")) == ()
    assert 1 not in s.refused and s.pending is s.latest and s.latest.version == 1


# -- revert ---------------------------------------------------------------------------------
def test_a_driving_model_that_predicts_worse_than_its_fallback_is_reverted():
    s = swap()
    first = s.current
    take(s, model(1))
    req = s.guard_pass(1)  # at once after a swap
    assert isinstance(req, Check) and req.driving.version == 1 and req.fallback is first and not req.unjudged
    assert infos(s.resolve(req, verdict("keep", 0.02))) == {"guard_error_m": 0.02}
    assert s.phase is Phase.STEADY
    req = ticks_until_check(s, 2)
    assert isinstance(req, Check)
    actions = s.resolve(req, verdict("revert", 0.09, "prediction error 0.09 m above 0.05 m"))
    assert infos(actions) == {"guard_error_m": 0.09, "reverted_from": "v1", "model_refused": "v1"}
    (d,) = diags(actions)
    assert d.code == "model_reverted" and d.key == f"{KEY}/v1"
    assert d.detail == "model v1 reverted to nominal: prediction error 0.09 m above 0.05 m"
    assert s.pending is first and 1 in s.refused and s.latest is None
    assert s.take_pending() is first and s.current is first
    assert s.fallbacks == []  # the reverted model is no fallback
    assert s.revert(s.current, "again") == ()  # a pinned model is never reverted


def test_a_position_error_growing_past_the_bound_reverts_the_pushed_model():
    s = swap(params={"max_tracking_error_m": 0.2})
    first = s.current
    assert s.tracked(0.5, jumps=0) == ()  # the pinned first model is not reverted
    take(s, model(1))
    assert s.tracked(0.10, 0) == () and s.tracked(0.25, 0) == ()
    (d,) = diags(s.tracked(0.35, 0))
    assert d.code == "model_reverted" and "position error 0.350 m grew more than 0.200 m above its best 0.100 m" \
        in d.detail
    assert s.pending is first


def test_a_jump_of_the_pose_an_activation_or_a_new_reference_restarts_the_tracking_bound():
    s = swap(params={"max_tracking_error_m": 0.2})
    take(s, model(1))
    s.tracked(0.1, 0)
    assert s.tracked(0.35, jumps=1) == ()  # a jump: the new best is 0.35
    s.reference_changed()
    assert s.tracked(0.5, 1) == ()
    s.set_active(False, 1)
    s.set_active(True, 1)
    assert s.tracked(0.6, 1) == () and s.current.version == 1


# -- inactive -------------------------------------------------------------------------------
def test_a_push_while_inactive_is_taken_at_once_and_checked_at_activation():
    s = swap()
    first = s.current
    assert s.set_active(False, 3) is None  # no candidate waits
    v1 = model(1)
    req = s.pushed(v1, 3)
    assert req.verdict is not None and req.verdict.decision == "accept"
    guard = FakeGuard()
    result = evaluate(guard, req)
    assert guard.calls == []  # no prediction: nothing of this controller's own to judge on
    s.resolve(req, result)
    assert s.pending is v1 and 1 not in s.proven
    assert s.take_pending() is v1 and s.phase is Phase.PROBATION
    assert s.guard_pass(3) is None  # the swap's own check is skipped while inactive
    req = s.guard_pass(3, force=True)  # at activation, before the first command
    assert isinstance(req, Check) and req.unjudged and req.fallback is first
    guard = FakeGuard(check=[Verdict("wait", None, None, 2, 1, "short"),
                             Verdict("revert", 0.01, 0.001, 2, 1, "one-interval error")])
    result = evaluate(guard, req)
    assert [c[3] for c in guard.calls] == [False, True] and not result.full_window
    (d,) = diags(s.resolve(req, result))
    assert d.detail.startswith("model v1 reverted to nominal") and s.pending is first
    assert s.set_active(True, 3) is None and s.active


def test_an_early_keep_does_not_prove_a_model_but_a_full_window_keep_does():
    s = swap(active=False)
    take_req = s.pushed(model(1), 1)
    s.resolve(take_req, evaluate(FakeGuard(), take_req))
    s.take_pending()
    s.set_active(True, 1)
    req = s.guard_pass(2)
    s.resolve(req, Evaluation(Verdict("keep", 0.001, None, 2, 1, "early"), full_window=False))
    assert s.phase is Phase.PROBATION
    req = s.guard_pass(3)  # probation: checked at every tick with new data
    assert isinstance(req, Check) and req.unjudged
    s.resolve(req, verdict("keep"))
    assert s.phase is Phase.STEADY and 1 in s.proven


def test_a_candidate_waiting_at_deactivation_is_taken_at_once():
    s = swap()
    s.resolve(s.pushed(model(1), 1), verdict("wait", None))
    req = s.set_active(False, 1)
    assert isinstance(req, Judgement) and req.verdict.decision == "accept"
    assert infos(s.resolve(req, evaluate(FakeGuard(), req)))["model_accepted"] == "v1"


def test_without_accept_when_inactive_a_push_is_judged_on_predictions():
    s = swap(active=False, params={"accept_when_inactive": False})
    req = s.pushed(model(1), 1)
    assert req.verdict is None


# -- fallback chain ---------------------------------------------------------------------------
def test_reverts_walk_back_the_fallback_chain_skipping_refused_models():
    s = swap()
    first = s.current
    v1, v2, v3 = model(1), model(2), model(3)
    for v in (v1, v2, v3):
        take(s, v)
    assert s.fallbacks == [first, v1, v2]
    s.revert(v3, "bad")
    assert s.take_pending() is v2 and s.fallbacks == [first, v1]
    s.revert(v2, "bad")
    assert s.take_pending() is v1 and s.fallbacks == [first]
    s.revert(v1, "bad")
    assert s.take_pending() is first and s.refused == {1, 2, 3}


def test_a_model_reverted_before_it_drives_falls_back_to_the_model_in_use():
    s = swap()
    take(s, model(1))
    v1 = s.current
    v2 = model(2)
    s.resolve(s.pushed(v2, 2), verdict("accept"))
    assert s.fallback_for(v2) is v1
    (d,) = diags(s.revert(v2, "bad"))
    assert "reverted to v1" in d.detail
    assert s.pending is None and s.take_pending() is None and s.current is v1 and s.latest is v1


def test_the_fallback_chain_is_bounded_and_ends_at_the_nominal_model():
    s = swap()
    for v in range(1, FALLBACK_DEPTH + 4):
        take(s, model(v))
    assert len(s.fallbacks) == FALLBACK_DEPTH
    for f in list(s.fallbacks):
        s.refused.add(f.version)
    assert s.fallback_for(s.current) is s.nominal


def test_a_push_during_a_revert_is_judged_against_the_fallback_which_stays_in_the_chain():
    s = swap()
    take(s, model(1))
    v1 = s.current
    take(s, model(2))
    v2 = s.current
    s.revert(v2, "bad")
    assert s.pending is v1 and s.phase is Phase.PENDING
    assert s.admit(2) != () and s.admit(3) == ()  # the reverted version is never taken again
    v3 = model(3)
    req = s.pushed(v3, 9)
    assert req.against is v1  # what drives from the next tick, not the reverted model
    s.resolve(req, verdict("accept"))
    assert s.pending is v3 and v1 in s.fallbacks
    assert s.take_pending() is v3
    assert v2 not in s.fallbacks and s.fallbacks[-1] is v1
    s.revert(v3, "bad")
    assert s.take_pending() is v1


def test_a_revert_of_a_model_that_no_longer_drives_does_nothing():
    s = swap()
    take(s, model(1))
    v1 = s.current
    take(s, model(2))
    assert s.revert(v1, "late verdict") == () and 1 not in s.refused and s.pending is None


# -- selection, guard off, failing predictions ----------------------------------------------------
def test_pinning_keeps_pushes_as_latest_and_latest_selects_the_newest():
    s = swap()
    s.resolve(s.pushed(model(1), 1), verdict("wait", None))
    pinned = model(-1)
    s.select(pinned)
    assert not s.follow_pushes and s.candidate is None and s.latest.version == 1 and s.pending is pinned
    assert s.pushed(model(2), 1) is None and s.latest.version == 2
    s.take_pending()
    assert s.guard_pass(5, force=True) is None  # pinned models are not checked
    s.select(None)
    assert s.follow_pushes and s.pending.version == 2
    s.take_pending()
    assert s.phase is Phase.PROBATION  # selected, never judged on a full window


def test_latest_with_nothing_pushed_selects_the_nominal_model():
    s = swap(follow_pushes=False)
    s.select(None)
    assert s.pending is s.nominal


def test_with_the_guard_off_every_push_is_taken_and_nothing_is_checked():
    s = swap(params={"enabled": False})
    req = s.pushed(model(1), 1)
    assert req.verdict.decision == "accept" and req.verdict.detail == "guard off"
    s.resolve(req, evaluate(FakeGuard(), req))
    s.take_pending()
    assert s.guard_pass(2, force=True) is None
    assert s.tracked(0.0, 0) == () and s.tracked(10.0, 0) == ()


@pytest.mark.parametrize("kind", ["judge", "check"])
def test_a_model_whose_prediction_fails_is_refused_or_reverted(kind):
    s = swap()
    if kind == "judge":
        req = s.pushed(model(1), 1)
        result = evaluate(FakeGuard(fail=True), req)
        assert result.verdict.decision == "refuse" and "prediction failed" in result.verdict.detail
        s.resolve(req, result)
        assert 1 in s.refused
    else:
        take(s, model(1))
        req = s.guard_pass(2)
        result = evaluate(FakeGuard(fail=True), req)
        assert result.verdict.decision == "revert"
        (d,) = diags(s.resolve(req, result))
        assert "prediction failed" in d.detail and s.pending is not None and 1 in s.refused
