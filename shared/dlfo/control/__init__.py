"""Transport-free IDA-PBC trajectory-tracking and pose-stabilisation control (DLFO paper Sec. 4).

Modules:
    so3: closed-form hat / vee / exp / log on SO(3).
    models: constant-term port-Hamiltonian models (nominal and parametrised Jackal, torque mode).
    references: pose goals and time-parameterised planar trajectories with body-twist feedforward.
    potentials: the shaped potentials V_d (parking and tracking) with analytic gradients.
    ida_pbc: the energy-shaping + damping-injection control law.
    plant: a batched RK4 port-Hamiltonian plant and a zero-order-hold closed-loop simulator.
    guard: scoring models on the controller's own recent driving (takeover / revert rules).
    hotswap: which model drives: the guarded hot-swap as a state machine (no bus, no threads).
    bench: control-step timing.

Typical use::

    from dlfo.control import IdaPbcController, IdaPbcParams, nominal_control_model, CircleReference
    ctrl = IdaPbcController(nominal_control_model(), IdaPbcParams())
    res = ctrl.compute(t, p, R, zeta, CircleReference())   # res.u: wheel torques (2,) [N m]
"""

from dlfo.control.errors import ControlInputError
from dlfo.control.ida_pbc import (
    PAPER_SIM_GAINS,
    ControlResult,
    GainParams,
    IdaPbcController,
    IdaPbcParams,
    RawGains,
    ResolvedGains,
    resolve_gains,
)
from dlfo.control.models import (
    ConstantModel,
    JackalTorqueParams,
    heavy_jackal_model,
    jackal_torque_model,
    nominal_control_model,
)
from dlfo.control.references import (
    CircleReference,
    LemniscateReference,
    PoseGoal,
    Reference,
    ReferenceSample,
    WaypointTrajectory,
)

__all__ = [
    "PAPER_SIM_GAINS", "CircleReference", "ConstantModel", "ControlInputError", "ControlResult",
    "GainParams", "IdaPbcController", "IdaPbcParams", "JackalTorqueParams", "LemniscateReference",
    "PoseGoal", "RawGains", "Reference", "ReferenceSample", "ResolvedGains", "WaypointTrajectory",
    "heavy_jackal_model", "jackal_torque_model", "nominal_control_model", "resolve_gains",
]
