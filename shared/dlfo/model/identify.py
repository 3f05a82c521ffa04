"""The identifiable quantities of a planar differential drive, for comparing models.

M, D and g scaled by the same factor leave the motion unchanged (the gauge freedom), so
only M^-1 g and M^-1 D can be compared between a learned model, the nominal model and the
true robot. The quantities reported here, in the body frame with twist order
(v_x, v_y, v_z, omega_x, omega_y, omega_z) and inputs (left, right):

- ``Minv_g_vx_left``, ``Minv_g_vx_right``: forward acceleration per unit input
  (torque mode: [m/s^2 per N m]);
- ``Minv_g_wz_left``, ``Minv_g_wz_right``: yaw acceleration per unit input
  ([rad/s^2 per N m]);
- ``Minv_D_vx``, ``Minv_D_vy``, ``Minv_D_wz``: diagonal of M^-1 D, the decay rates [1/s].

A model (:class:`PortHamiltonianSE3`) is evaluated at rest (zero twist) at the identity
pose, where state-dependent terms are taken.

The true robot (:class:`dlfo.sim.truth.TrueDiffDriveModel`) writes M as a free rigid body,
but the floor holds v_z, roll and pitch and the tyres hold v_y at zero. Its planar motion
therefore follows M, D, g restricted to the free directions (v_x, omega_z) (the constraint
forces take the rest), not the free-body inverse: the forward gain of a wheel torque is
1 / (r (m + 2 J_w / r^2)), not the larger value the pitch coupling of the free-body
inverse would give. Its ``Minv_D_vy`` is D_vy / M_vy, zero in simulation: lateral motion is
held by tyre contact, not by damping, so no relative error is given against it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: (name, twist row, input column) of the M^-1 g entries, and (name, twist index) of the
#: M^-1 D diagonal entries.
GAIN_ENTRIES = (("Minv_g_vx_left", 0, 0), ("Minv_g_vx_right", 0, 1),
                ("Minv_g_wz_left", 5, 0), ("Minv_g_wz_right", 5, 1))
DAMPING_ENTRIES = (("Minv_D_vx", 0), ("Minv_D_vy", 1), ("Minv_D_wz", 5))
QUANTITIES = tuple(e[0] for e in GAIN_ENTRIES) + tuple(e[0] for e in DAMPING_ENTRIES)
#: Free directions of planar rolling without slip: v_x and omega_z.
PLANAR = (0, 5)
#: Below this |true value| (relative to the largest true value of its kind) no relative
#: error is given.
ZERO_TOL = 1e-9


def rest_state(dtype: Any = None) -> Any:
    """(18,) torch state at the identity pose with zero twist."""
    import torch

    x = torch.zeros(18, dtype=dtype or torch.float64)
    x[3:12] = torch.eye(3, dtype=x.dtype).reshape(9)
    return x


def _pick(Minv_g: np.ndarray, Minv_D: np.ndarray) -> dict[str, float]:
    out = {name: float(Minv_g[row, col]) for name, row, col in GAIN_ENTRIES}
    out |= {name: float(Minv_D[i, i]) for name, i in DAMPING_ENTRIES}
    return out


def model_quantities(model: Any) -> dict[str, float]:
    """The quantities of a :class:`~dlfo.model.PortHamiltonianSE3` at rest, identity pose."""
    import torch

    if int(getattr(model, "n_inputs", 2)) != 2:
        raise ValueError("the identifiable quantities are defined for two inputs (left, right)")
    dtype = next(model.parameters()).dtype
    with torch.no_grad():
        ident = model.identifiable(rest_state(dtype))
    return _pick(ident["Minv_g"].double().cpu().numpy(), ident["Minv_D"].double().cpu().numpy())


def planar_quantities(M: np.ndarray, D: np.ndarray, g: np.ndarray) -> dict[str, float]:
    """The quantities of a robot rolling on the plane without slip, from its (6, 6) M, D
    and (6, 2) g written as a free body (see the module docstring)."""
    M, D, g = (np.asarray(a, dtype=np.float64) for a in (M, D, g))
    if M.shape != (6, 6) or D.shape != (6, 6) or g.shape != (6, 2):
        raise ValueError(f"expected M, D (6, 6) and g (6, 2), got {M.shape}, {D.shape}, {g.shape}")
    idx = np.asarray(PLANAR)
    Mr = M[np.ix_(idx, idx)]
    Minv_g = np.zeros((6, 2))
    Minv_D = np.zeros((6, 6))
    Minv_g[idx] = np.linalg.solve(Mr, g[idx])
    Minv_D[np.ix_(idx, idx)] = np.linalg.solve(Mr, D[np.ix_(idx, idx)])
    Minv_D[1, 1] = D[1, 1] / M[1, 1]
    return _pick(Minv_g, Minv_D)


def relative_errors(values: dict[str, float], truth: dict[str, float]) -> dict[str, float | None]:
    """value / true - 1 per quantity (positive: larger in magnitude than the truth, for
    either sign); None where the true value is zero."""
    out: dict[str, float | None] = {}
    for group in (tuple(e[0] for e in GAIN_ENTRIES), tuple(e[0] for e in DAMPING_ENTRIES)):
        scale = max((abs(truth[k]) for k in group if k in truth), default=0.0)
        for k in group:
            if k not in values or k not in truth:
                continue
            t = truth[k]
            out[k] = None if abs(t) <= ZERO_TOL * max(scale, 1.0) else values[k] / t - 1.0
    return out


def compare(models: dict[str, dict[str, float]], truth: dict[str, float] | None) -> dict[str, Any]:
    """``{"<label>": quantities, ..., "true": quantities, "rel_err": {"<label>": ...}}``."""
    out: dict[str, Any] = dict(models)
    if truth is not None:
        out["true"] = dict(truth)
        out["rel_err"] = {label: relative_errors(q, truth) for label, q in models.items()}
    return out
