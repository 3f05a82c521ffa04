"""Faults a deployment meets, on loopback, secured as deployed (mutual TLS, the generated
access-control lists, every service in client mode with its own identity).

The scenarios are those of ``dlfo bench faults`` (:mod:`dlfo.apps.bench_faults`), with a
shorter link cut: 15 s at least, half as long again as the 10 s link lease, and on until the
robot's router has dropped the link, so the workstation's has to open a new one.
"""

from __future__ import annotations

import pytest

from dlfo.apps.bench_faults import link_cut, router_restart

# recovery times are bounded: measured alone
pytestmark = [pytest.mark.integration, pytest.mark.timeout(240), pytest.mark.exclusive]

#: Longest time the system may take to drive again once the router is back [s]: the
#: clients retry every 4 s at most, then TLS, declarations and one control period.
RESTART_RECOVERY_BOUND_S = 12.0
#: Longest time the learner may take to catch up after the link is back [s].
LINK_RECOVERY_BOUND_S = 30.0


def test_robot_router_killed_and_restarted(tmp_path):
    r = router_restart(tmp_path, outage_s=3.0)
    # the services reconnected by themselves: same processes, driving again within the bound
    assert r["services_survived"]
    assert r["recovery_s"] <= RESTART_RECOVERY_BOUND_S, r
    # the simulator's watchdog held the robot still while the link was down
    assert r["applied_during_outage"] >= 20, r
    assert r["outage_inputs_not_held"] == 0, r
    # journal-class samples published during the outage were recovered: none lost, none twice
    assert r["applied_lost"] == 0, r
    assert r["events_sent"] >= 8 and r["events_lost"] == 0 and r["events_duplicated"] == 0, r


def test_workstation_link_cut(tmp_path):
    r = link_cut(tmp_path, cut_s=15.0)
    assert r["services_survived"]
    # the cut outlasted the link lease: the robot's side saw the learner go, and come back
    assert r["link_dropped"], f"no drop seen in {r['cut_s']} s of cut"
    assert r["link_reopened"], f"dropped after {r['drop_seen_after_s']} s, never reopened"
    # the robot kept driving on its model while the workstation was unreachable
    assert r["model_kept"] and r["cmd_rate_during_cut_hz"] >= 15.0, r
    # the learner caught up afterwards: every trajectory event once
    assert r["recovery_s"] <= LINK_RECOVERY_BOUND_S, r
    assert r["events_sent"] >= 20 and r["events_lost"] == 0 and r["events_duplicated"] == 0, r
