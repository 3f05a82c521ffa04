"""The demo's report: ``report.json`` (every metric) and ``report.md`` with PNG plots."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

import numpy as np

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


def plot_tracking(run_dir: Path, report: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for kind, rows in report.get("tracking", {}).items():
        fig, ax = plt.subplots(figsize=(5.5, 5))
        ref = next(iter(rows.values()))["ref_path"]
        ax.plot(*np.asarray(ref).T, "k--", lw=1, label="reference")
        for label, res in rows.items():
            ax.plot(*np.asarray(res["path"]).T, color=COLORS.get(label), lw=1.2,
                    label=f"{label} ({100 * res['rmse_pos_m']:.1f} cm RMSE)")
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
    st = report.get("stabilization", {})
    if st:
        fig, ax = plt.subplots(figsize=(6, 3.5))
        labels = list(st)
        width = 0.8 / max(len(labels), 1)
        for i, label in enumerate(labels):
            d = [100 * r["final_dist_m"] for r in st[label]["runs"]]
            ax.bar(np.arange(len(d)) + i * width, d, width, color=COLORS.get(label), label=label)
        ax.set_yscale("log")
        ax.set_xticks(np.arange(5) + width, [str(tuple(int(v) for v in r["start"])) for r in st[labels[0]]["runs"]],
                      fontsize=7)
        ax.set_ylabel("final distance [cm]")
        ax.set_title("pose stabilisation after 30 s")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(run_dir / "stabilization.png", dpi=110)
        plt.close(fig)
        files.append("stabilization.png")
    return files


#: Bar colour of the true robot in the identifiable-quantities plot.
TRUE_COLOR = "tab:gray"


def plot_identifiable(run_dir: Path, report: dict) -> list[str]:
    """``identifiable.png``: each identifiable quantity, nominal, learned and true side by side."""
    from dlfo.model.identify import DAMPING_ENTRIES, GAIN_ENTRIES

    ident = report.get("identifiable") or {}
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
    for row, (unit, names) in zip(axes, rows):
        for ax, name in zip(row, names):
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


def write_report(run_dir: str | Path, report: dict) -> None:
    run_dir = Path(run_dir)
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
    (run_dir / "report.json").write_text(json.dumps(_json_safe(report), indent=2))
    (run_dir / "report.md").write_text(markdown(report, plots))


def markdown(report: dict, plots: list[str]) -> str:
    lines = ["# dlfo demo report", ""]
    if report.get("error"):
        lines += [f"**The run stopped early:** {report['error']}", ""]
    lr = report.get("learning", {}).get("heldout_pos_err_2s_m", {})
    model = report.get("model", {})
    if model:
        lines += [f"Model v{model.get('version')} (sha256 `{model.get('sha256', '')[:16]}...`), "
                  f"pushes seen: {model.get('pushes')}.", ""]
    if lr:
        n, le = lr.get("nominal"), lr.get("learned")
        if le is not None:
            vs = f", nominal {100 * n:.1f} cm ({n / max(le, 1e-12):.1f}x)" if n is not None else ""
            lines += [f"Held-out 2 s open-loop position error: learned {100 * le:.2f} cm{vs}.", ""]
        else:
            lines += ["Held-out 2 s open-loop position error: not available in metres (the held-out "
                      "trajectories had no complete true states).", ""]
    if report.get("checks"):
        if report.get("passed"):
            lines += ["**All checks passed.**", ""]
        else:
            lines += ["**Failed checks:** " + ", ".join(report.get("failed_checks", [])), ""]
    lines += ["## Tracking (position RMSE after the first period)", "", "| reference | nominal | learned | oracle |",
              "| --- | --- | --- | --- |"]
    for kind, rows in report.get("tracking", {}).items():
        cells = [f"{100 * rows[k]['rmse_pos_m']:.2f} cm" if k in rows else "-" for k in ("nominal", "learned", "oracle")]
        lines.append(f"| {kind} | " + " | ".join(cells) + " |")
    lines += ["", "## Pose stabilisation (after 30 s)", "", "| start (x, y, yaw deg) | model | final distance | final yaw | t < 5 cm | t < 2 cm |",
              "| --- | --- | --- | --- | --- | --- |"]
    for label, st in report.get("stabilization", {}).items():
        for r in st["runs"]:
            t5 = "-" if r["time_to_5cm_s"] is None else f"{r['time_to_5cm_s']:.1f} s"
            t2 = "-" if r["time_to_2cm_s"] is None else f"{r['time_to_2cm_s']:.1f} s"
            lines.append(f"| {tuple(r['start'])} | {label} | {100 * r['final_dist_m']:.2f} cm | "
                         f"{r['final_yaw_deg']:.2f} deg | {t5} | {t2} |")
    lines += identifiable_markdown(report.get("identifiable") or {})
    if report.get("adaptation"):
        lines += ["", "## Adaptation to a payload change (lemniscate RMSE)", ""]
        for phase, res in report["adaptation"].items():
            if not isinstance(res, dict):
                lines.append(f"- {phase}: {res}")
                continue
            lines.append(f"- {phase}: {100 * res['rmse_pos_m']:.2f} cm (model {res['model_version']})")
    lines += ["", "## Checks", "", "| check | result | value | limit | note |", "| --- | --- | --- | --- | --- |"]
    for name, c in report.get("checks", {}).items():
        if not isinstance(c, dict):
            lines.append(f"| {name} | - | {c} | - | - |")
            continue
        state = {True: "pass", False: "**FAIL**", None: "n/a"}[c.get("passed")]
        value, limit = c.get("value"), c.get("limit")
        lines.append(f"| {name} | {state} | {_fmt(value)} | {_fmt(limit)} | {c.get('reason') or ''} |")
    lines += ["", "## Wall time", ""] + [f"- {k}: {v:.1f} s" for k, v in report.get("wall_s", {}).items()]
    lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in plots]
    lines += ["", "Recording: `run.mcap` (open it in Foxglove). Effective configuration: `config.yaml`.", ""]
    return "\n".join(lines)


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
