"""Port-Hamiltonian neural ODE on SE(3) learned from point-cloud correspondences.

Implements Sec. 3 of "Hamiltonian Dynamics Learning from Point Cloud Observations for
Nonholonomic Mobile Robot Control" (DLFO), building on Duong et al., "Port-Hamiltonian
Neural ODE Networks on Lie Groups for Robot Dynamics Learning and Control".

Quick start::

    from dlfo.model import FitParams, PortHamiltonianSE3, fit, make_dataset, make_nominal
    data = make_dataset(n_traj=8, n_steps=100, n_points=20)      # synthetic correspondences
    model = PortHamiltonianSE3(make_nominal())                    # equals the nominal model
    result = fit(model, data, FitParams(iterations=150))
    print(result.identifiable["Minv_g"], result.identifiable["Minv_D"])

Every public name is imported on first use (PEP 562), so a light module of this package
can be imported without loading torch.
"""

from typing import TYPE_CHECKING

from dlfo.lazy import lazy_getattr

#: Public name -> the module that defines it.
_LAZY = {
    "HamiltonianAdapter": "dlfo.model.adapter",
    "BlackBoxODE": "dlfo.model.blackbox",
    "CheckpointError": "dlfo.model.checkpoint",
    "StabilityReport": "dlfo.model.checkpoint",
    "check_stability": "dlfo.model.checkpoint",
    "fingerprint": "dlfo.model.checkpoint",
    "load_weights": "dlfo.model.checkpoint",
    "save_weights": "dlfo.model.checkpoint",
    "weights_sha256": "dlfo.model.checkpoint",
    "TrajectorySet": "dlfo.model.data",
    "FitError": "dlfo.model.fitting",
    "FitParams": "dlfo.model.params",
    "FitResult": "dlfo.model.fitting",
    "fit": "dlfo.model.fitting",
    "ModelOptions": "dlfo.model.params",
    "PortHamiltonianSE3": "dlfo.model.hamiltonian",
    "IntegratorParams": "dlfo.model.integrate",
    "rollout": "dlfo.model.integrate",
    "ModelRejected": "dlfo.model.loading",
    "load_control_model": "dlfo.model.loading",
    "load_model_file": "dlfo.model.loading",
    "load_pushed_model": "dlfo.model.loading",
    "selectable_model": "dlfo.model.loading",
    "observation_loss": "dlfo.model.loss",
    "penalty": "dlfo.model.loss",
    "predict_points": "dlfo.model.loss",
    "state_loss": "dlfo.model.loss",
    "NominalParams": "dlfo.physics.nominal",
    "make_nominal": "dlfo.physics.nominal",
    "odometry_states": "dlfo.model.odometry",
    "open_loop_error": "dlfo.model.open_loop",
    "make_dataset": "dlfo.model.synthetic",
    "perturbed_truth": "dlfo.model.synthetic",
}

if TYPE_CHECKING:
    from dlfo.model.adapter import HamiltonianAdapter
    from dlfo.model.blackbox import BlackBoxODE
    from dlfo.model.checkpoint import (
        CheckpointError,
        StabilityReport,
        check_stability,
        fingerprint,
        load_weights,
        save_weights,
        weights_sha256,
    )
    from dlfo.model.data import TrajectorySet
    from dlfo.model.fitting import FitError, FitParams, FitResult, fit
    from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
    from dlfo.model.integrate import IntegratorParams, rollout
    from dlfo.model.loading import (
        ModelRejected,
        load_control_model,
        load_model_file,
        load_pushed_model,
        selectable_model,
    )
    from dlfo.model.loss import observation_loss, penalty, predict_points, state_loss
    from dlfo.model.odometry import odometry_states
    from dlfo.model.open_loop import open_loop_error
    from dlfo.model.synthetic import make_dataset, perturbed_truth
    from dlfo.physics.nominal import NominalParams, make_nominal


__getattr__ = lazy_getattr(__name__, _LAZY)


__all__ = [
    "BlackBoxODE", "CheckpointError", "FitError", "FitParams", "FitResult", "HamiltonianAdapter",
    "IntegratorParams", "ModelOptions", "ModelRejected", "NominalParams", "PortHamiltonianSE3",
    "StabilityReport", "TrajectorySet", "check_stability", "fingerprint", "fit", "load_control_model",
    "load_model_file", "load_pushed_model", "load_weights", "make_dataset", "make_nominal", "observation_loss",
    "odometry_states", "open_loop_error", "penalty", "perturbed_truth", "predict_points", "rollout",
    "save_weights", "selectable_model", "state_loss", "weights_sha256",
]
