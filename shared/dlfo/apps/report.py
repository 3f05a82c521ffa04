"""The demo's report: ``report.json`` (every metric) and ``report.md`` with PNG plots.

Each phase of ``dlfo demo`` returns a typed result (:class:`CollectResult`,
:class:`ModelInfo`, :class:`LearningResult`, :class:`StabilisationResult`,
:class:`TrackingResult`, :class:`AdaptationResult`, :class:`CheckResults`) and
:class:`DemoReport` holds them all. ``report.json`` is ``DemoReport.model_dump(mode="json")``:
the field names are the file's keys, and a phase that did not run (``None``) has no key,
so ``DemoReport.model_validate(json.loads(text))`` reads a stored report back unchanged.
Units are in the field names (``_m``, ``_deg``, ``_rad``, ``_s``) or, where a key has
none, in the field's docstring.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, field_validator, model_serializer

from dlfo.config.sections import StabilizationSection

log = logging.getLogger(__name__)

COLORS = {"nominal": "tab:red", "learned": "tab:blue", "oracle": "tab:green"}


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj


class _Result(BaseModel):
    """A part of the report: keys it does not know (from other versions) are kept."""

    model_config = ConfigDict(extra="allow")


class _Sparse(_Result):
    """A part of the report whose ``None`` fields are left out of the dump (not run, not measured)."""

    @model_serializer(mode="wrap")
    def _drop_none(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out = handler(self)
        return {k: v for k, v in out.items() if v is not None or k in (self.model_extra or {})}


class WallTimes(_Sparse):
    """Wall-clock time of each phase [s] (``report.json`` ``wall_s``); a phase not reached has no key."""

    launch: float | None = None
    """Router and services up and ready [s]."""
    collect: float | None = None
    """Driving the collection trajectories [s]."""
    learn: float | None = None
    """Registration catching up and the final model [s]."""
    evaluate: float | None = None
    """Stabilisation and tracking with every model [s]: the models that need no learned
    one are driven while the learner trains its final model, so this overlaps ``learn``."""
    total: float | None = None
    """The whole run, report included [s]."""


class TimingSegment(_Result):
    """Where one stretch of the run's time went (``report.json`` ``timing``): the stretches
    follow each other and end at the named event."""

    name: str
    """The event that ends the stretch: ``launch``, ``collect`` (the last trajectory
    driven), ``catch_up`` (registration done), ``evaluate_without_learned`` (the models that
    need no learned one), ``final_model``, ``evaluate_learned``, ``report``; the two in the
    middle come in the order they happened."""
    wall_s: float
    """Length of the stretch [s]."""
    cpu_s: dict[str, float] = Field(default_factory=dict)
    """CPU time per process in the stretch [s] (user + system, with child processes:
    the learner's training worker); ``demo`` is the demo process itself."""
    sim_s: dict[str, float] = Field(default_factory=dict)
    """The simulator's own wall time in the stretch [s]: ``physics``, ``lidar`` (casting),
    ``publish``, ``wait_command`` (lockstep: waiting for the controller, the bus round trip
    included), from its status (once a second, so a boundary is within about 1 s)."""


class CollectResult(_Result):
    """What the collection phase drove."""

    trajectories: int
    """Number of persistently exciting trajectories driven."""
    steps: int
    """Control steps driven over all trajectories."""


class ModelInfo(_Result):
    """The learner's model the evaluation uses (``report.json`` ``model``)."""

    version: int
    sha256: str
    architecture: str
    """Architecture fingerprint."""
    metrics: dict[str, float]
    """The learner's metrics of the push (``ModelWeights.metrics``; see :func:`dlfo.apps.demo.heldout_metres`)."""
    pushes: list[int]
    """Versions of every model pushed during the run, in order."""


class HeldoutError(_Result):
    """Held-out 2 s open-loop position error [m] from true states; None where not in metres."""

    nominal: float | None
    learned: float | None


class LearningResult(_Result):
    """The learn phase's held-out figures."""

    heldout_pos_err_2s_m: HeldoutError
    heldout_obs_loss: float | None
    """Held-out observation loss (no unit) where the learner had no metre figure, else None."""


class StabilisationRun(_Result):
    """One pose stabilisation to the origin from one start (``demo.evaluation.stabilization``)."""

    start: list[float]
    """(x [m], y [m], yaw [deg]) of the start."""
    final_dist_m: float
    final_yaw_deg: float
    time_to_5cm_s: float | None
    """First time within 5 cm of the goal [s], None if never."""
    time_to_2cm_s: float | None
    """First time within 2 cm of the goal [s], None if never."""
    model_version: str
    """The controller's model version during most of the run."""


class StabilisationResult(_Result):
    """Pose stabilisation of one model from each start (``demo.evaluation.stabilization.starts`` order)."""

    runs: list[StabilisationRun]


class TrackingResult(_Result):
    """One model tracking one reference (by default for two periods, errors over the second)."""

    rmse_pos_m: float
    rmse_yaw_rad: float
    path: list[list[float]]
    """Driven (x, y) [m], every 4th state."""
    ref_path: list[list[float]]
    """Reference (x, y) [m] at the same times."""
    model_version: str
    """The controller's model version during most of the run."""


class AdaptationPhase(_Result):
    """One change of the payload-change scenario (the payload added, or removed), driven
    without stopping. Errors are position RMSE [m] against the reference; times [s] of
    simulated driving after the change."""

    change: str
    """``payload added`` or ``payload removed``."""
    t_change_s: float
    """When it happened, from the start of the tracking [s]."""
    rmse_before_m: float
    """Over the period before the change."""
    rmse_first_window_m: float
    """Over the first ``demo.adaptation.window_s`` after the change."""
    recover_s: float | None
    """Driving until the RMSE over the sliding ``window_s`` is back within the recovery
    multiple of the pre-change RMSE (the end of that window); None: not within the run."""
    rmse_adapted_m: float
    """Over the last ``window_s`` before the next change (or the end)."""
    detected_s: float | None
    """When the controller reported the change (``model/change``), after it; None: not reported."""
    pushes: list[int]
    """Versions of the models pushed after the change."""
    swaps: list[list[Any]]
    """``[t [s], model version]`` each time the controller's model changed after the change."""
    nominal_m: float | None = None
    oracle_m: float | None = None
    """The nominal and the oracle (the true robot in this state) on the same reference."""


class AdaptationResult(_Result):
    """``--scenario payload-change``: one reference tracked without stopping while a payload
    is added and then removed (see :class:`AdaptationPhase`)."""

    reference: str
    phases: list[AdaptationPhase]
    series: dict[str, list[float]]
    """``t`` [s] and ``err_m`` [m] of the whole run, every 4th state (the plot's data)."""


class Check(_Result):
    """One success check: ``passed`` is None where it does not apply."""

    value: float | str | None
    """The checked figure, in the unit of the check's name (``_m``, ``_deg``; a ratio has none)."""
    limit: float | None
    passed: bool | None
    reason: str | None


class CheckResults(_Result):
    """The demo's success criteria (see :func:`dlfo.apps.demo.evaluate_checks`)."""

    checks: dict[str, Check]
    failed_checks: list[str]
    passed: bool


class DemoReport(_Sparse):
    """Everything ``dlfo demo`` measured: ``report.json`` is its ``model_dump(mode="json")``.

    Fields are in the file's key order; a phase that did not run is None and has no key.
    """

    config: dict[str, Any] | None = None
    """The effective configuration (``DlfoConfig`` as JSON)."""
    seed: int | None = None
    versions: dict[str, str] | None = None
    """Python and package versions."""
    wall_s: WallTimes = Field(default_factory=WallTimes)
    run_dir: str | None = None
    scenario: str | None = None
    checks: dict[str, Check] = Field(default_factory=dict)
    robot_interface: dict[str, Any] | None = None
    """Which robot interface the run used (``robot``, ``interface``, ``input_mode``, ...)."""
    collect: CollectResult | None = None
    model: ModelInfo | None = None
    learning: LearningResult | None = None
    stabilization: dict[str, StabilisationResult] | None = None
    """Per model label (``nominal``, ``learned``, ``oracle``)."""
    tracking: dict[str, dict[str, TrackingResult]] | None = None
    """Per reference (``demo.evaluation.tracking``: ``circle``, ``lemniscate``), then per model label."""
    adaptation: AdaptationResult | None = None
    error: str | None = None
    """Why the run stopped early; None when it completed."""
    recording: dict[str, Any] | None = None
    """Size of ``run.mcap`` (``mcap_mb``, ``driving_min``, ...) or ``error``."""
    identifiable: dict[str, Any] | None = None
    """M^-1 g and diag(M^-1 D) of the models (see :func:`dlfo.apps.demo.identifiable`) or ``error``."""
    timing: list[TimingSegment] | None = None
    """Where the run's time went, stretch by stretch (see :class:`TimingSegment`)."""
    failed_checks: list[str] | None = None
    passed: bool | None = None

    @field_validator("config", "robot_interface", "recording", "identifiable", mode="before")
    @classmethod
    def _plain(cls, value: Any) -> Any:
        return _json_safe(value)

    def record_checks(self, result: CheckResults) -> None:
        """Store the checks' outcome (``checks``, ``failed_checks``, ``passed``)."""
        self.checks, self.failed_checks, self.passed = result.checks, result.failed_checks, result.passed


def as_report(report: DemoReport | dict) -> DemoReport:
    """A :class:`DemoReport` from a report or a ``report.json`` dict."""
    return report if isinstance(report, DemoReport) else DemoReport.model_validate(report)


def _stabilization_s(report: DemoReport) -> float:
    """How long each stabilisation run of the report's run lasted [s]."""
    ev = (((report.config or {}).get("demo") or {}).get("evaluation")) or {}
    default = StabilizationSection.model_fields["duration_s"].default
    return float((ev.get("stabilization") or {}).get("duration_s", default))


def plot_tracking(run_dir: Path, report: DemoReport) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for kind, rows in (report.tracking or {}).items():
        fig, ax = plt.subplots(figsize=(5.5, 5))
        ref = next(iter(rows.values())).ref_path
        ax.plot(*np.asarray(ref).T, "k--", lw=1, label="reference")
        for label, res in rows.items():
            ax.plot(*np.asarray(res.path).T, color=COLORS.get(label), lw=1.2,
                    label=f"{label} ({100 * res.rmse_pos_m:.1f} cm RMSE)")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{kind} tracking, same gains")
        ax.legend(fontsize=8)
        fig.tight_layout()
        name = f"tracking_{kind}.png"
        fig.savefig(run_dir / name, dpi=110)
        plt.close(fig)
        files.append(name)
    st = report.stabilization or {}
    if st:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        labels = list(st)
        width = 0.8 / max(len(labels), 1)
        for i, label in enumerate(labels):
            d = [100 * r.final_dist_m for r in st[label].runs]
            ax.bar(np.arange(len(d)) + i * width, d, width, color=COLORS.get(label), label=label)
        ax.set_yscale("log")
        first = st[labels[0]].runs
        ax.set_xticks(np.arange(len(first)) + width, [str(tuple(int(v) for v in r.start)) for r in first], fontsize=7)
        ax.set_ylabel("final distance [cm]")
        ax.set_title(f"pose stabilisation after {_stabilization_s(report):g} s")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(run_dir / "stabilization.png", dpi=110)
        plt.close(fig)
        files.append("stabilization.png")
    if report.adaptation is not None and report.adaptation.series.get("t"):
        files.append(plot_adaptation(run_dir, report.adaptation, plt))
    return files


def plot_adaptation(run_dir: Path, ad: AdaptationResult, plt: Any) -> str:
    """``adaptation.png``: the position error over the run, each change, report, push and
    swap marked."""
    fig, ax = plt.subplots(figsize=(9, 3.5))
    t, err = np.asarray(ad.series["t"]), 100 * np.asarray(ad.series["err_m"])
    ax.plot(t, err, color="tab:blue", lw=0.8, label="position error")
    for i, ph in enumerate(ad.phases):
        ax.axvline(ph.t_change_s, color="tab:red", lw=1.5, label="change" if i == 0 else None)
        ax.text(ph.t_change_s, ax.get_ylim()[1] if err.size else 1.0, f" {ph.change}", color="tab:red",
                fontsize=7, va="top")
        if ph.detected_s is not None:
            ax.axvline(ph.t_change_s + ph.detected_s, color="tab:orange", ls=":", lw=1.2,
                       label="change reported" if i == 0 else None)
        for k, (ts, version) in enumerate(ph.swaps):
            ax.axvline(float(ts), color="tab:green", ls="--", lw=0.9, label="model swapped in" if i == k == 0 else None)
            ax.text(float(ts), 0, f" {version}", color="tab:green", fontsize=6, rotation=90, va="bottom")
        if ph.oracle_m is not None:
            end = ad.phases[i + 1].t_change_s if i + 1 < len(ad.phases) else float(t[-1])
            ax.hlines(100 * ph.oracle_m, ph.t_change_s, end, colors="tab:gray", lw=1,
                      label="oracle RMSE (same load)" if i == 0 else None)
    ax.set_xlabel("driving time [s]")
    ax.set_ylabel("position error [cm]")
    ax.set_title(f"{ad.reference}: tracking while the payload changes")
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(run_dir / "adaptation.png", dpi=110)
    plt.close(fig)
    return "adaptation.png"


#: Bar colour of the true robot in the identifiable-quantities plot.
TRUE_COLOR = "tab:gray"


def plot_identifiable(run_dir: Path, report: DemoReport) -> list[str]:
    """``identifiable.png``: each identifiable quantity, nominal, learned and true side by side."""
    from dlfo.model.identify import DAMPING_ENTRIES, GAIN_ENTRIES

    ident = report.identifiable or {}
    labels = [k for k in ("nominal", "learned", "true") if isinstance(ident.get(k), dict)]
    if not labels:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = (("M^-1 g", [e[0] for e in GAIN_ENTRIES]), ("M^-1 D [1/s]", [e[0] for e in DAMPING_ENTRIES]))
    # one panel per quantity: the gains and rates differ by orders of magnitude
    fig, axes = plt.subplots(2, 4, figsize=(10, 5))
    x = np.arange(len(labels))
    for row, (unit, names) in zip(axes, rows, strict=False):
        for ax, name in zip(row, names, strict=False):
            vals = [ident[label].get(name, np.nan) for label in labels]
            ax.bar(x, vals, 0.7, color=[COLORS.get(label, TRUE_COLOR) for label in labels])
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_xticks(x, labels, fontsize=7)
            ax.tick_params(axis="y", labelsize=7)
            ax.set_title(name, fontsize=8)
        for ax in row[len(names):]:
            ax.axis("off")
        row[0].set_ylabel(unit, fontsize=8)
    fig.suptitle(f"identifiable quantities {ident.get('evaluated_at', 'at rest')}", fontsize=10)
    fig.tight_layout()
    fig.savefig(run_dir / "identifiable.png", dpi=110)
    plt.close(fig)
    return ["identifiable.png"]


def write_report(run_dir: str | Path, report: DemoReport | dict) -> None:
    """``report.json`` (``report.model_dump(mode="json")``), ``report.md`` and the plots in ``run_dir``."""
    run_dir = Path(run_dir)
    report = as_report(report)
    plots: list[str] = []
    try:
        plots = plot_tracking(run_dir, report)
    except Exception:  # noqa: BLE001 - the numbers matter more than the pictures
        log.exception("tracking plots failed")
    try:
        plots += plot_identifiable(run_dir, report)
    except Exception:  # noqa: BLE001
        log.exception("identifiable-quantities plot failed")
    learner_dir = run_dir / "learner"
    for name in ("loss.png", "so3_drift.png", "terms.png"):
        if (learner_dir / name).exists():
            shutil.copy(learner_dir / name, run_dir / name)
            plots.append(name)
    (run_dir / "report.json").write_text(json.dumps(report.model_dump(mode="json"), indent=2))
    (run_dir / "report.md").write_text(markdown(report, plots))


def markdown(report: DemoReport, plots: list[str]) -> str:
    lines = ["# dlfo demo report", ""]
    if report.error:
        lines += [f"**The run stopped early:** {report.error}", ""]
    lr = report.learning.heldout_pos_err_2s_m if report.learning else None
    model = report.model
    if model:
        lines += [f"Model v{model.version} (sha256 `{model.sha256[:16]}...`), "
                  f"pushes seen: {model.pushes}.", ""]
    if lr:
        n, le = lr.nominal, lr.learned
        if le is not None:
            vs = f", nominal {100 * n:.1f} cm ({n / max(le, 1e-12):.1f}x)" if n is not None else ""
            lines += [f"Held-out 2 s open-loop position error: learned {100 * le:.2f} cm{vs}.", ""]
        else:
            lines += ["Held-out 2 s open-loop position error: not available in metres (the held-out "
                      "trajectories had no complete true states).", ""]
    if report.checks:
        if report.passed:
            lines += ["**All checks passed.**", ""]
        else:
            lines += ["**Failed checks:** " + ", ".join(report.failed_checks or []), ""]
    lines += ["## Tracking (position RMSE after the first period)", "", "| reference | nominal | learned | oracle |",
              "| --- | --- | --- | --- |"]
    for kind, rows in (report.tracking or {}).items():
        cells = [f"{100 * rows[k].rmse_pos_m:.2f} cm" if k in rows else "-" for k in ("nominal", "learned", "oracle")]
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    lines += ["", f"## Pose stabilisation (after {_stabilization_s(report):g} s)", "",
              "| start (x, y, yaw deg) | model | final distance | final yaw | t < 5 cm | t < 2 cm |",
              "| --- | --- | --- | --- | --- | --- |"]
    for label, st in (report.stabilization or {}).items():
        for r in st.runs:
            t5 = "-" if r.time_to_5cm_s is None else f"{r.time_to_5cm_s:.1f} s"
            t2 = "-" if r.time_to_2cm_s is None else f"{r.time_to_2cm_s:.1f} s"
            lines.append(f"| {tuple(r.start)} | {label} | {100 * r.final_dist_m:.2f} cm | "
                         f"{r.final_yaw_deg:.2f} deg | {t5} | {t2} |")
    lines += identifiable_markdown(report.identifiable or {})
    if report.adaptation:
        ad = report.adaptation
        lines += ["", f"## Adaptation while tracking ({ad.reference}, position RMSE)", "",
                  "| change | at | before | first window | recovered after | adapted | nominal | oracle "
                  "| reported after | pushes | swaps |", "|" + " --- |" * 11]
        for ph in ad.phases:
            rec = "-" if ph.recover_s is None else f"{ph.recover_s:.1f} s"
            det = "-" if ph.detected_s is None else f"{ph.detected_s:.1f} s"
            lines.append(f"| {ph.change} | {ph.t_change_s:.1f} s | {_cm(ph.rmse_before_m)} "
                         f"| {_cm(ph.rmse_first_window_m)} | {rec} | {_cm(ph.rmse_adapted_m)} | {_cm(ph.nominal_m)} "
                         f"| {_cm(ph.oracle_m)} | {det} "
                         f"| {len(ph.pushes)} | {', '.join(str(v) for _, v in ph.swaps) or '-'} |")
    lines += ["", "## Checks", "", "| check | result | value | limit | note |", "| --- | --- | --- | --- | --- |"]
    for name, c in report.checks.items():
        state = {True: "pass", False: "**FAIL**", None: "n/a"}[c.passed]
        lines.append(f"| {name} | {state} | {_fmt(c.value)} | {_fmt(c.limit)} | {c.reason or ''} |")
    lines += ["", "## Wall time", ""] + [f"- {k}: {v:.1f} s" for k, v in report.wall_s.model_dump().items()]
    lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    lines += ["", "Recording: `run.mcap` (open it in Foxglove). Effective configuration: `config.yaml`.", ""]
    return "\n".join(lines)


def _cm(value_m: float | None) -> str:
    return "-" if value_m is None else f"{100 * value_m:.2f} cm"


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def identifiable_markdown(ident: dict) -> list[str]:
    """The identifiable-quantities section of ``report.md`` (empty without data)."""
    from dlfo.model.identify import QUANTITIES

    if ident.get("error"):
        return ["", "## Identifiable quantities", "", f"Not computed: {ident['error']}"]
    if "nominal" not in ident:
        return []
    labels = [k for k in ("nominal", "learned", "true") if isinstance(ident.get(k), dict)]
    errs = ident.get("rel_err") or {}
    err_labels = [k for k in ("nominal", "learned") if k in errs]
    head = labels + [f"{k} error" for k in err_labels]
    lines = ["", "## Identifiable quantities", "",
             f"Evaluated {ident.get('evaluated_at', 'at rest')}; true robot: {ident.get('true_robot', '-')}. "
             "M, D and g scale together (the gauge), so only M^-1 g and M^-1 D compare. "
             "Error: value / true - 1; none where the true value is zero (the true "
             "robot's lateral motion is held by the tyres, not by damping).", "",
             "| quantity | " + " | ".join(head) + " |", "| --- |" + " --- |" * len(head)]
    for q in QUANTITIES:
        cells = [_fmt(ident[k].get(q)) for k in labels]
        for k in err_labels:
            e = errs[k].get(q)
            cells.append("-" if e is None else f"{100 * e:+.1f} %")
        lines.append(f"| {q} | " + " | ".join(cells) + " |")
    return lines
