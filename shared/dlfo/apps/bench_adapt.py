"""``dlfo bench adapt``: the payload-change scenario N times (seeds 0..N-1).

Each run is ``dlfo demo --scenario payload-change`` (the whole demo, then the adaptation
while tracking, :mod:`dlfo.apps.adapt`). The JSON gives, over the runs and both changes
(the payload added, then removed): ``recover_s_max`` (the longest driving until tracking
recovered; null when a change never recovered), ``rmse_before_cm`` and
``rmse_after_change_cm`` (means over the runs, the payload added: the RMSE before it and
over the first window after it), ``rmse_adapted_cm_max`` (the worst adapted RMSE),
``adapted_over_before_max`` (the worst adapted RMSE over its run's pre-change RMSE),
``oracle_with_payload_cm`` (mean), ``detected_s_max`` (the slowest report of a change) and
``runs_passed`` (runs whose every check passed, the scenario's included).
"""

from __future__ import annotations

from typing import Any

from dlfo.apps.bench_demo import RUN_TIMEOUT_S, run_demos

#: A scenario run drives the demo and about 4 minutes more.
ADAPT_RUN_TIMEOUT_S = RUN_TIMEOUT_S + 900.0


def run_summary(report: dict[str, Any] | None) -> dict[str, Any]:
    """The scenario's figures of one run (None where absent)."""
    from dlfo.apps.demo import evaluate_checks

    ad = (report or {}).get("adaptation") or {}
    phases = ad.get("phases") or []
    if not phases:
        return {"passed": False, "phases": []}
    return {"passed": bool(evaluate_checks(report).passed), "phases": phases}


def _cm(x: float | None) -> float | None:
    return None if x is None else 100.0 * float(x)


def aggregate(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The flat JSON of the bench from the runs' summaries (see the module docstring)."""
    sums = [run_summary(r.get("report")) for r in runs]
    phases = [p for s in sums for p in s["phases"]]
    added = [p for s in sums for p in s["phases"][:1]]
    recovers = [p.get("recover_s") for p in phases]
    ratios = [p["rmse_adapted_m"] / p["rmse_before_m"] for s in sums for p in s["phases"][:1]
              if p.get("rmse_before_m")]

    def mean(xs: list[float | None]) -> float | None:
        xs = [x for x in xs if x is not None]
        return sum(xs) / len(xs) if xs else None

    return {
        "runs": len(runs),
        "runs_passed": sum(1 for s in sums if s["passed"]),
        "recover_s_max": None if not phases or any(r is None for r in recovers) else max(recovers),
        "rmse_before_cm": _cm(mean([p.get("rmse_before_m") for p in added])),
        "rmse_after_change_cm": _cm(mean([p.get("rmse_first_window_m") for p in added])),
        "rmse_adapted_cm_max": _cm(max((p["rmse_adapted_m"] for p in phases), default=None)),
        "adapted_over_before_max": max(ratios, default=None),
        "oracle_with_payload_cm": _cm(mean([p.get("oracle_m") for p in added])),
        "detected_s_max": None if not phases or any(p.get("detected_s") is None for p in phases)
        else max(p["detected_s"] for p in phases),
        "wall_s_max": max((r.get("wall_s", 0.0) for r in runs), default=None),
    }


def run_bench(runs: int = 3, load: int = 0, keep: bool = False, overrides: list[str] | None = None,
              config: str | None = None, output_dir: str | None = None,
              timeout_s: float = ADAPT_RUN_TIMEOUT_S) -> dict[str, Any]:
    """Run the scenario ``runs`` times beside ``load`` busy loops (see the module docstring)."""
    results, bench_dir = run_demos("adapt", runs, load, keep, overrides, config, output_dir, timeout_s,
                                   ("--scenario", "payload-change"))
    out = aggregate(results)
    out["load"] = load
    out["output_dir"] = str(bench_dir)
    return out
