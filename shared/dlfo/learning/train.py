"""Offline training from recordings (``dlfo train --mcap FILE... -o DIR``).

The workflow for a real robot: record on the robot (``dlfo record`` or ``dlfo collect``),
train on a workstation, push the model back (``dlfo run controller --set
controller.model=DIR/model.safetensors``, or publish it on ``model/weights``).

Writes ``DIR/model.safetensors`` (safetensors weights with the architecture in the
header), ``DIR/metrics.json`` (the held-out scores of the learned and the nominal model,
named as the learner publishes them (:mod:`dlfo.learning.metrics`: ``heldout_pos_err_m``
and ``heldout_pos_err_nominal_m`` in metres, floats, when every held-out trajectory has
complete true states, else ``heldout_obs_loss`` and ``heldout_obs_loss_nominal``), the
identifiable quantities M^-1 g and M^-1 D, the loss curve, timings, the effective config),
``DIR/config.yaml`` and plots in the spirit of the paper's figures 3-4: ``loss.png``,
``so3_drift.png`` and ``terms.png`` (M^-1, g, D_v, D_omega and V along a held-out
trajectory).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from dlfo.config import DlfoConfig, dump_config
from dlfo.config.factories import build_model, configured_extrinsic, fit_params, point_time_spec
from dlfo.learning import metrics as names
from dlfo.learning.dataset import Recording, TrajectorySet, build_trajectories, recording_dt
from dlfo.learning.rounds import HeldoutScores
from dlfo.runtime.service import setup_logging

log = logging.getLogger("dlfo.learning.train")


@dataclass
class TrainOutcome:
    """A fit and its held-out scores.

    Attributes:
        metrics: the fit's figures for ``metrics.json`` (names in :mod:`dlfo.learning.metrics`).
        heldout: the held-out scores (:func:`score_heldout`), computed once.
        test: the held-out trajectories as scored (for plots).
    """

    model: Any
    metrics: dict[str, Any] = field(default_factory=dict)
    losses: list[float] = field(default_factory=list)
    heldout: HeldoutScores | None = None
    test: TrajectorySet | None = None


def evaluate_heldout(model: Any, data: TrajectorySet, horizon_s: float, dtype: str = "float32"
                     ) -> dict[str, float] | None:
    """Held-out open-loop position error, when the data carries complete true states
    (:meth:`TrajectorySet.known_states`); the arrays are taken as ``dtype``
    (``learner.dtype``)."""
    from dlfo.model import open_loop_error

    t = data.to_torch(dtype)
    if t.states is None:
        return None
    horizon = min(horizon_s, t.n_steps * t.dt)
    return open_loop_error(model, t.states, t.u, t.dt, horizon_s=horizon)


def heldout_score(model: Any, data: TrajectorySet, cfg: DlfoConfig) -> float:
    """Held-out score, lower is better: the open-loop position error [m] when true states
    exist (simulation), else the observation loss on the held-out correspondences."""
    import torch

    from dlfo.model import IntegratorParams
    from dlfo.model.fitting import batch_loss, make_batch

    err = evaluate_heldout(model, data, cfg.learner.eval_horizon_s, cfg.learner.dtype)
    if err is not None:
        return float(err["mean_m"])
    params = fit_params(cfg)
    dtype = next(model.parameters()).dtype
    with torch.no_grad():
        loss, _ = batch_loss(model, make_batch(data, params, "cpu", dtype), data.dt, params, IntegratorParams())
    return float(loss)


def heldout_set(held: TrajectorySet) -> tuple[str, TrajectorySet]:
    """The unit of the held-out scores and the trajectories to score: metres
    (:data:`~dlfo.learning.metrics.UNIT_METRES`) when every held-out trajectory has complete
    true states and inputs (simulation), else the observation loss on all of them (their
    states dropped: an incomplete truth is never scored as a distance)."""
    complete = held.complete_truth()
    if complete is not None and complete.u.shape[0] == held.u.shape[0]:
        return names.UNIT_METRES, complete
    return names.UNIT_OBS_LOSS, replace(held, states=None)


def score_heldout(cfg: DlfoConfig, held: TrajectorySet, candidate: Any, nominal: Any,
                  published: Any = None) -> tuple[HeldoutScores, TrajectorySet]:
    """The candidate's, the nominal model's and the published model's (if any) scores on
    the same held-out trajectories, in the unit :func:`heldout_set` picks; with the
    trajectories as scored."""
    unit, test = heldout_set(held)
    scores = HeldoutScores(unit=unit, candidate=heldout_score(candidate, test, cfg),
                           nominal=heldout_score(nominal, test, cfg),
                           published=heldout_score(published, test, cfg) if published is not None else None,
                           trajectories=int(held.u.shape[0]))
    return scores, test


def data_config(cfg: DlfoConfig, trajectories: TrajectorySet) -> DlfoConfig:
    """The config with the facts the data carry in place of configured ones: the input
    mode of the recorded inputs (``sim.input.mode``, which picks the model's input map).
    Built once per data set: :func:`fit_from_config` takes its result."""
    mode = trajectories.input_mode
    if mode is None or mode == cfg.sim.input.mode:
        return cfg
    log.warning("the data's inputs are %s inputs: training a %s model (sim.input.mode=%s)", mode, mode,
                cfg.sim.input.mode)
    sim = cfg.sim.model_copy(update={"input": cfg.sim.input.model_copy(update={"mode": mode})})
    return cfg.model_copy(update={"sim": sim})


def torch_threads(configured: int) -> int:
    """``learner.threads``, capped by the ``OMP_NUM_THREADS`` environment variable when it
    is set to a positive number."""
    try:
        cap = int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        cap = 0
    return min(configured, cap) if cap > 0 else configured


def fit_from_config(cfg: DlfoConfig, trajectories: TrajectorySet, *, model: Any = None, nominal: Any = None,
                    published: Any = None, iterations: int | None = None, held_out: int | None = None
                    ) -> TrainOutcome:
    """Train on all but the held-out trajectories, then score the result, the nominal
    model and ``published`` (if given) on them (:func:`score_heldout`).

    ``cfg`` is the data's config (:func:`data_config`, built by the caller); ``nominal`` the
    nominal model built from it (None: built here). ``model`` is trained in place (None: a
    copy of the nominal model)."""
    import copy

    import torch

    from dlfo.model import fit

    torch.set_num_threads(torch_threads(cfg.learner.threads))
    torch.manual_seed(cfg.seed)
    held = held_out if held_out is not None else cfg.learner.held_out
    if trajectories.u.shape[0] > held:
        train_set, test_set = trajectories.split(held)
    else:
        train_set, test_set = trajectories, trajectories
    nominal = nominal if nominal is not None else build_model(cfg)
    model = model if model is not None else copy.deepcopy(nominal)
    t0 = time.perf_counter()
    result = fit(model, train_set, fit_params(cfg, iterations))
    wall = time.perf_counter() - t0
    metrics: dict[str, Any] = {
        names.TRAIN_WALL_S: wall, names.ITERATIONS: result.iterations, names.DIVERGED: result.diverged,
        names.FINAL_LOSS: result.losses[-1] if result.losses else float("nan"),
        names.DATA: trajectories.info,
        names.IDENTIFIABLE: {k: np.asarray(v).tolist() for k, v in (result.identifiable or {}).items()},
    }
    scores, test = score_heldout(cfg, test_set, model, nominal, published)
    return TrainOutcome(model=model, metrics=metrics, losses=list(result.losses), heldout=scores, test=test)


def outcome_metrics(outcome: TrainOutcome) -> dict[str, Any]:
    """``metrics.json``'s figures: the fit's, and the held-out scores by name (with
    ``heldout_improvement``, nominal over learned, in metres)."""
    out = dict(outcome.metrics)
    h = outcome.heldout
    if h is not None:
        out.update(h.metrics())
        if h.unit == names.UNIT_METRES:
            out[names.HELDOUT_IMPROVEMENT] = h.nominal / max(h.candidate, 1e-9)
    return out


def so3_drift(model: Any, data: TrajectorySet) -> np.ndarray:
    """||R R^T - I|| along open-loop rollouts of the held-out data (per step)."""
    import torch

    from dlfo.model import rollout

    t = data.to_torch(next(model.parameters()).dtype)
    with torch.no_grad():
        x0 = t.states[:, 0] if t.states is not None else t.x0
        X = rollout(model, x0, t.u, t.dt)
        R = X[..., 3:12].reshape(*X.shape[:-1], 3, 3)
        err = (R @ R.transpose(-1, -2) - torch.eye(3, dtype=R.dtype)).flatten(-2).norm(dim=-1)
    return err.max(0).values.double().cpu().numpy()


def write_outputs(out_dir: str | Path, cfg: DlfoConfig, outcome: TrainOutcome, test_data: TrajectorySet) -> Path:
    """model.safetensors, metrics.json, config.yaml and the plots."""
    from dlfo.model import fingerprint, save_weights, weights_sha256

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    blob = save_weights(outcome.model)
    (out / "model.safetensors").write_bytes(blob)
    metrics = dict(outcome_metrics(outcome), sha256=weights_sha256(blob), architecture=fingerprint(outcome.model),
                   losses=outcome.losses, seed=cfg.seed)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=float))
    (out / "config.yaml").write_text(dump_config(cfg))
    try:
        plot_training(out, outcome, test_data)
    except Exception:  # noqa: BLE001 - plots are a convenience; the model is written
        log.exception("plotting failed")
    return out


def plot_training(out: Path, outcome: TrainOutcome, data: TrajectorySet) -> None:
    """loss.png, so3_drift.png and terms.png (along the first trajectory of ``data``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(outcome.losses)
    ax.set_xlabel("iteration")
    ax.set_ylabel("training loss")
    ax.set_title("observation-space loss")
    fig.tight_layout()
    fig.savefig(out / "loss.png", dpi=110)
    plt.close(fig)

    drift = so3_drift(outcome.model, data)
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.semilogy(np.arange(len(drift)) * data.dt, np.maximum(drift, 1e-17))
    ax.set_xlabel("time [s]")
    ax.set_ylabel("max ||R R^T - I||")
    ax.set_title("SO(3) constraint along held-out rollouts")
    fig.tight_layout()
    fig.savefig(out / "so3_drift.png", dpi=110)
    plt.close(fig)

    model = outcome.model
    t_data = data.to_torch(next(model.parameters()).dtype)
    x = (t_data.states[0] if t_data.states is not None else t_data.x0[:1].expand(t_data.n_steps + 1, -1))
    n = len(x)

    def per_step(a: torch.Tensor) -> np.ndarray:  # constant terms come as (6, k): repeat them
        a = a.double()
        return (a.expand(n, *a.shape) if a.dim() == 2 else a).cpu().numpy()

    with torch.no_grad():
        q = torch.cat([x[:, :3], x[:, 3:12]], -1)
        L = model.mass_factor(q)
        M = per_step(model.mass(q))
        Minv = np.linalg.inv(M)
        g = per_step(model.gain(q))
        P = torch.as_tensor(M @ x[:, 12:18, None].double().cpu().numpy()).squeeze(-1).to(x.dtype)
        D = per_step(model.bound_damping(model.raw_damping(q, P), L))
    t = np.arange(n) * data.dt
    fig, axes = plt.subplots(2, 3, figsize=(11, 6))
    for i, (name, val) in enumerate([("M^-1 (v_x, v_x)", Minv[:, 0, 0]), ("M^-1 (w_z, w_z)", Minv[:, 5, 5]),
                                     ("g (v_x, left)", g[:, 0, 0]), ("g (w_z, right)", g[:, 5, 1])]):
        axes.flat[i].plot(t, val)
        axes.flat[i].set_title(name)
    axes.flat[4].plot(t, D[:, 0, 0], label="D_v x")
    axes.flat[4].plot(t, D[:, 5, 5], label="D_w z")
    axes.flat[4].legend()
    axes.flat[4].set_title("D_v, D_omega")
    with torch.no_grad():
        V = model.potential(q).double().cpu().numpy() if hasattr(model, "potential") else np.zeros(len(t))
    axes.flat[5].plot(t, np.broadcast_to(V, t.shape))
    axes.flat[5].set_title("V [J]")
    for a in axes.flat:
        a.set_xlabel("time [s]")
    fig.suptitle("learned terms along a held-out trajectory")
    fig.tight_layout()
    fig.savefig(out / "terms.png", dpi=110)
    plt.close(fig)


def _train_error(text: str) -> SystemExit:
    """One line on stderr, exit code 2, no model written."""
    return SystemExit(f"dlfo train: {text}")


def _read_ros2_bag(cfg: DlfoConfig, paths: list[str]) -> tuple[Recording, DlfoConfig]:
    """A ROS 2 bag as a recording, registered offline with the live path's filter and
    registration settings, and the config with ``collect.dt_s`` set to the LiDAR's period."""
    from dlfo.learning.dataset import BagError, bag_dt, read_ros2_mcap, split_continuous
    from dlfo.learning.offline import register_offline
    from dlfo.wire.ros2 import topic_name

    lc, rb = cfg.learner, cfg.ros2_bridge
    try:
        rec = read_ros2_mcap(paths, cloud_topic=lc.ros2_cloud_topic, command_topic=lc.ros2_command_topic,
                             command_field=lc.ros2_command_field, extrinsic=configured_extrinsic(cfg),
                             command_mode=cfg.sim.input.mode,
                             joint_states_topic=topic_name(rb.namespace, rb.joint_states_topic),
                             left_joints=rb.left_joints, right_joints=rb.right_joints,
                             wheel_radius_m=rb.effective_radius_m, track_m=rb.effective_separation_m,
                             base_frame=rb.base_frame,
                             point_time=point_time_spec(cfg))
    except BagError as exc:
        raise _train_error(str(exc)) from None
    print(f"read {len(rec.clouds)} clouds and {len(rec.commands)} commands from the ROS 2 bag")
    dt = bag_dt(rec)
    if dt is not None and abs(dt - cfg.collect.dt_s) > 0.1 * cfg.collect.dt_s:
        print(f"the LiDAR period in the bag is {dt:.4g} s: training with collect.dt_s={dt:.4g} "
              f"(configured {cfg.collect.dt_s:g})")
        cfg = cfg.model_copy(update={"collect": cfg.collect.model_copy(update={"dt_s": round(dt, 6)})})
        cfg = _rk4_safe_damping(cfg)
    lc = cfg.learner
    if lc.initial_state == "odometry" and lc.scheme == "multiple_shooting":
        # windows start from registration odometry, so a trajectory may start in motion
        made = split_continuous(rec, dt=cfg.collect.dt_s, steps=cfg.collect.steps, min_trajectories=lc.held_out + 1)
        if made:
            print(f"the bag holds fewer than {lc.held_out + 1} driving runs (pauses of more than 2.5 dt split "
                  f"them): cut into {made} trajectories of collect.steps={cfg.collect.steps} intervals")
    rec.pairs = register_offline(rec.clouds, cfg, m_corr=lc.correspondences)
    return rec, cfg


def _rk4_safe_damping(cfg: DlfoConfig) -> DlfoConfig:
    """At a long LiDAR period the model's damping bound (``max_damping_rate``, 50 1/s) can
    be beyond what fixed-step RK4 integrates stably over one interval (2.785 / dt: 27.9 1/s
    at 0.1 s): lower it to 90 % of that limit, and say so."""
    from dlfo.model.hamiltonian import RK4_STABILITY_LIMIT

    opts = cfg.learner.model_options
    bound = opts.max_damping_rate
    limit = RK4_STABILITY_LIMIT / cfg.collect.dt_s
    if bound is None or bound < limit:
        return cfg
    safe = round(0.9 * limit, 3)
    print(f"learner.model_options.max_damping_rate {bound:g} 1/s is beyond the RK4 limit {limit:.1f} 1/s at "
          f"dt {cfg.collect.dt_s:g} s: training with {safe:g} 1/s")
    opts = opts.model_copy(update={"max_damping_rate": safe})
    return cfg.model_copy(update={"learner": cfg.learner.model_copy(update={"model_options": opts})})


def _check_data(ts: TrajectorySet, cfg: DlfoConfig) -> None:
    """Refuse data that cannot give a model worth writing (the reason names what to fix)."""
    info = ts.info
    if info["pairs_used"] == 0:
        raise _train_error(f"no interval of the {info['trajectories']} trajectories has both registration pairs "
                           f"and a known input ({info['intervals_missing_input']} of {info['intervals']} without an "
                           f"input, from {info['input_source']}): no model written")
    if info["trajectories"] <= cfg.learner.held_out:
        raise _train_error(f"the recording holds {info['trajectories']} trajectory(ies) (runs of scans split by "
                           f"pauses of more than 2.5 x collect.dt_s={cfg.collect.dt_s:g} s), and "
                           f"learner.held_out={cfg.learner.held_out} are kept for the held-out check: record "
                           "pauses between driving runs, or lower learner.held_out")


def cli_train(cfg: DlfoConfig, args: argparse.Namespace) -> int:
    setup_logging("train")
    if not args.mcap:
        raise SystemExit("dlfo train needs --mcap FILE [FILE ...]")
    for path in args.mcap:
        if not Path(path).is_file():
            raise _train_error(f"{path}: no such file")
    out = args.output or "out/train"
    if args.paper:
        from dlfo.config.presets import with_preset

        cfg = with_preset(cfg, "paper", only=["learner.iterations"])
    if cfg.learner.ros2_cloud_topic:
        rec, cfg = _read_ros2_bag(cfg, args.mcap)
    else:
        try:
            rec = Recording.from_mcap(args.mcap, robot_id=None)
        except Exception as exc:  # noqa: BLE001 - a damaged file: one line, not a traceback
            from dlfo.recording.mcaplog import RECOVER_HINT

            raise _train_error(f"cannot read {' '.join(args.mcap)}: {exc} ({RECOVER_HINT})") from None
    dt = recording_dt(rec)  # the interval the trajectories' events carry
    if dt is not None and abs(dt - cfg.collect.dt_s) > 1e-9:
        print(f"the recording's trajectories were driven at dt {dt:g} s: training with collect.dt_s={dt:g} "
              f"(configured {cfg.collect.dt_s:g})")
        cfg = _rk4_safe_damping(cfg.model_copy(update={"collect": cfg.collect.model_copy(update={"dt_s": dt})}))
    try:
        ts = build_trajectories(rec, dt=cfg.collect.dt_s, m_corr=cfg.learner.correspondences, cfg=cfg)
    except ValueError as exc:
        raise _train_error(str(exc)) from None
    cfg = data_config(cfg, ts)
    print(f"data: {ts.info}")
    _check_data(ts, cfg)
    from tqdm import tqdm

    from dlfo.model import FitError

    with tqdm(total=1, desc="train", unit="run") as bar:
        try:
            outcome = fit_from_config(cfg, ts)
        except FitError as exc:
            raise _train_error(f"{exc} (see learner.model_options)") from None
        bar.update(1)
    write_outputs(out, cfg, outcome, outcome.test if outcome.test is not None else ts)
    h = outcome.heldout
    if h is not None and h.unit == names.UNIT_METRES:
        print(f"held-out {cfg.learner.eval_horizon_s:g} s position error: nominal {h.nominal * 100:.1f} cm, "
              f"learned {h.candidate * 100:.1f} cm ({h.nominal / max(h.candidate, 1e-9):.1f}x)")
    elif h is not None:
        print(f"held-out observation loss: nominal {h.nominal:.4g}, learned {h.candidate:.4g}")
    print(f"wrote {out}/model.safetensors, metrics.json, loss.png, so3_drift.png, terms.png")
    return 0
