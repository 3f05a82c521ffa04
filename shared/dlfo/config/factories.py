"""The numerical cores' parameter objects and models, built from the configuration tree.

Where sections of :class:`~dlfo.config.DlfoConfig` become what the cores take (the cores
never see the tree): the simulator's parameters, the scan pipeline's stages, the nominal
model (:func:`nominal_params`, the one construction every user shares), the learner's start
model and fitting parameters, references and the named control models. Sections that are
core parameter models already (``controller.law``, ``controller.guard``) are passed as they
are; the learner's round rules are read by its service. Services, training and the apps import it;
``import dlfo.config`` does not, and the cores are imported only when a factory is called,
so importing this module loads neither MuJoCo, torch, Open3D nor SciPy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dlfo.config import DlfoConfig

if TYPE_CHECKING:
    from dlfo.config.sections import ReferenceSection
    from dlfo.control.models import ConstantModel
    from dlfo.control.references import Reference
    from dlfo.model import FitParams, PortHamiltonianSE3
    from dlfo.physics.nominal import NominalParams
    from dlfo.physics.terms import HamiltonianModelLike
    from dlfo.registration.filtering import FilterParams
    from dlfo.registration.pipeline import ScanFilter, ScanRegistration
    from dlfo.sim.params import SimParams
    from dlfo.wire.messages import ReferenceTrajectory

#: Seed stream of the registration service's correspondence draws: SeedSequence([seed, 7]).
LIVE_SEED_STREAM = 7


def sim_params(cfg: DlfoConfig) -> SimParams:
    """The simulator's parameters from the ``sim`` section (the true robot, or the nominal
    one with ``sim.nominal``)."""
    from dlfo.sim.params import SimParams, WorldParams, nominal_sim_params

    sc = cfg.sim
    world = WorldParams(name=sc.world, seed=sc.world_seed)
    if sc.nominal:
        return nominal_sim_params(input=sc.input, physics=sc.physics, lidar=sc.lidar, world=world)
    return SimParams(robot=sc.robot, input=sc.input, physics=sc.physics, lidar=sc.lidar, world=world)


def filter_params(cfg: DlfoConfig) -> FilterParams:
    """Scan filtering (range crop, self-body box, voxel size) from ``lidar_ingest``."""
    from dlfo.registration.filtering import FilterParams

    ic = cfg.lidar_ingest
    box = ic.self_box
    return FilterParams(min_range_m=ic.min_range_m, max_range_m=ic.max_range_m, body_box_min=box[:3],
                        body_box_max=box[3:], voxel_size_m=ic.voxel_m or None, min_points=ic.min_points)


def configured_extrinsic(cfg: DlfoConfig) -> np.ndarray:
    """T_body_sensor, (4, 4) homogeneous [m], from ``lidar_ingest.extrinsic_xyz`` [m] and
    ``extrinsic_rpy`` [rad]: maps sensor-frame points into the body frame."""
    from dlfo.geometry import make_transform, rpy_to_matrix

    ic = cfg.lidar_ingest
    return make_transform(rpy_to_matrix(*ic.extrinsic_rpy), np.asarray(ic.extrinsic_xyz))


def point_time_spec(cfg: DlfoConfig):  # type: ignore[no-untyped-def]
    """How clouds' per-point times are read (``lidar_ingest.point_time``), as a
    :class:`dlfo.registration.pointcloud2.PointTimeSpec`."""
    from dlfo.registration.pointcloud2 import PointTimeSpec

    pt = cfg.lidar_ingest.point_time
    return PointTimeSpec(driver=pt.driver, field=pt.field, unit_s=pt.unit_s, relative_to=pt.relative_to)


def reference_from_config(rc: ReferenceSection) -> Reference:
    """The controller's configured reference (``controller.reference``): a circle, a
    lemniscate or a pose goal (x, y [m], yaw [rad], world frame)."""
    from dlfo.control.references import CircleReference, LemniscateReference, PoseGoal

    if rc.kind == "circle":
        return CircleReference(radius_m=rc.radius_m, period_s=rc.period_s, center=rc.center)
    if rc.kind == "lemniscate":
        return LemniscateReference(a_m=rc.a_m, period_s=rc.period_s, center=rc.center)
    x, y, yaw = rc.goal
    return PoseGoal(x=x, y=y, yaw=yaw)


#: ``reference/trajectory`` params -> the ``controller.reference`` field they set.
_REFERENCE_PARAMS = {"radius_m": "radius_m", "a_m": "a_m", "period_s": "period_s"}


def reference_from_message(msg: ReferenceTrajectory) -> Reference:
    """A published reference: a circle or lemniscate from ``params`` (``radius_m``, ``a_m``,
    ``period_s``, centre ``cx``, ``cy`` [m, s]; a missing one takes the default of
    ``controller.reference``), a pose goal from one sample, or waypoints from the samples
    (t [s], x, y [m], yaw [rad]; times increasing). Built as :func:`reference_from_config`
    builds the configured one.

    Raises:
        ValueError: the message does not describe a valid reference (the text says why).
    """
    from pydantic import ValidationError

    from dlfo.config.sections import ReferenceSection
    from dlfo.control.references import WaypointTrajectory

    s = np.asarray(msg.samples, dtype=np.float64)
    fields: dict = {"kind": msg.kind}
    if msg.kind in ("circle", "lemniscate"):
        p = msg.params
        fields.update({f: p[k] for k, f in _REFERENCE_PARAMS.items() if k in p})
        if "cx" in p or "cy" in p:
            fields["center"] = (p.get("cx", 0.0), p.get("cy", 0.0))
    elif msg.kind == "pose":
        if len(s) != 1:
            raise ValueError("a pose reference holds exactly one sample")
        fields["goal"] = (float(s[0, 1]), float(s[0, 2]), float(s[0, 3]))
    else:
        if len(s) < 2 or np.any(np.diff(s[:, 0]) <= 0):
            raise ValueError("waypoints need at least two samples with increasing times")
        return WaypointTrajectory(t=s[:, 0], x=s[:, 1], y=s[:, 2], yaw=np.unwrap(s[:, 3]))
    try:
        section = ReferenceSection(**fields)
    except ValidationError as exc:
        bad = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"{msg.kind} reference: {bad}") from None
    return reference_from_config(section)


def nominal_params(cfg: DlfoConfig) -> NominalParams:
    """The nominal model's M, D and g: ``learner.nominal_robot`` and ``learner.nominal_damping``
    in the robot's input mode (``sim.input.mode``: wheel torques, or wheel-speed increments
    for a robot under a wheel-speed loop). The one construction of the nominal model: the
    learner starts from it, the controller drives it as ``nominal``, the guard falls back to it.
    """
    from dlfo.physics.nominal import make_nominal

    lc = cfg.learner
    return make_nominal(robot=lc.nominal_robot, input_mode=cfg.sim.input.mode, damping=lc.nominal_damping)


def nominal_control_model(cfg: DlfoConfig) -> ConstantModel:
    """:func:`nominal_params` as the controller's constant model, version ``nominal``."""
    from dlfo.control.models import nominal_control_model as constant_nominal

    return constant_nominal(nominal_params(cfg))


def named_control_model(choice: str, cfg: DlfoConfig, payload_mass_kg: float = 0.0,
                        payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> HamiltonianModelLike:
    """The control model a name means (``controller.model``, ``select_model``): ``nominal``
    (also ``latest``, until a model is pushed; :func:`nominal_control_model`) or ``oracle``
    (the simulator's true robot, ``sim``, version ``oracle``; with ``payload_mass_kg`` [kg] > 0
    carrying that payload at ``payload_offset_m`` [m, body frame])."""
    if choice in ("nominal", "latest"):
        return nominal_control_model(cfg)
    if choice != "oracle":
        raise ValueError(f"no control model is named {choice!r}")
    from dlfo.sim.params import PayloadParams
    from dlfo.sim.truth import TrueDiffDriveModel

    params = sim_params(cfg)
    if payload_mass_kg > 0:
        payload = PayloadParams(mass_kg=payload_mass_kg, offset_m=payload_offset_m)
        params = params.model_copy(update={"robot": params.robot.model_copy(update={"payload": payload})})
    model = TrueDiffDriveModel(params)
    model.version = "oracle"
    return model


def build_model(cfg: DlfoConfig) -> PortHamiltonianSE3:
    """The untrained model (equal to the nominal) the learner starts from."""
    import torch

    from dlfo.model import PortHamiltonianSE3

    lc = cfg.learner
    nominal = nominal_params(cfg)
    dtype = torch.float64 if lc.dtype == "float64" else torch.float32
    return PortHamiltonianSE3(nominal, lc.model_options, dtype=dtype)


def fit_params(cfg: DlfoConfig, iterations: int | None = None) -> FitParams:
    """The fitting parameters from ``learner`` (``iterations`` overrides
    ``learner.iterations``)."""
    from dlfo.model.params import FitParams

    lc = cfg.learner
    return FitParams.from_settings(lc, iterations=iterations or lc.iterations)


def scan_filter(cfg: DlfoConfig) -> ScanFilter:
    """The scan pipeline's filter stage (:mod:`dlfo.registration.pipeline`) with the
    ``lidar_ingest`` settings: ranges, self box, voxel, minimum points, the configured
    extrinsic for clouds that carry none. Live ingest and offline registration both use it."""
    from dlfo.registration.pipeline import ScanFilter

    return ScanFilter(filter_params(cfg), configured_extrinsic(cfg))


def scan_registration(cfg: DlfoConfig, *, rng: np.random.Generator | None = None,
                      correspondences: int | None = None, sensor_origin_from_config: bool = True
                      ) -> ScanRegistration:
    """The scan pipeline's registration stage with the ``registration`` settings (method,
    parameters, pairing, de-skew).

    ``rng``: the correspondence draws (default: the live service's stream of ``cfg.seed``);
    ``correspondences``: M (default ``registration.correspondences``);
    ``sensor_origin_from_config``: fill an unset ``sensor_origin_m`` from
    ``lidar_ingest.extrinsic_xyz`` (a service that sees body-frame scans only), else from the
    first cloud's own extrinsic.
    """
    from dlfo.registration.pipeline import ScanRegistration

    rc = cfg.registration
    params = rc.params
    if params.sensor_origin_m is None and sensor_origin_from_config:
        params = params.model_copy(update={"sensor_origin_m": tuple(cfg.lidar_ingest.extrinsic_xyz)})
    if rng is None:
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, LIVE_SEED_STREAM]))
    return ScanRegistration(rc.method, params, correspondences or rc.correspondences, rng, rc.pairing,
                            deskew=rc.deskew, deskew_max_age_s=rc.deskew_max_age_s)
