"""Adapter from a learned model to the controller contract (dlfo.physics.terms)."""

from __future__ import annotations

import numpy as np
import torch

from dlfo.physics.terms import ModelTerms
from dlfo.model.hamiltonian import PortHamiltonianSE3


class HamiltonianAdapter:
    """Implements :class:`dlfo.physics.terms.HamiltonianModelLike` for a
    :class:`PortHamiltonianSE3`.

    Constant terms (M, D, g, and dV when V is the nominal gravity or zero) are evaluated once
    and returned as cached float64 arrays (copies), so ``terms`` costs microseconds. State-
    dependent terms are evaluated per call under ``torch.no_grad`` (dV by one autograd call;
    the damping bound with the exact spectral radius).
    Call :meth:`refresh` after the model's weights change.

    Args:
        model: the model (its weights are snapshotted by :meth:`refresh`).
        version: version string reported to the controller.
    """

    def __init__(self, model: PortHamiltonianSE3, version: str = "learned") -> None:
        if not isinstance(model, PortHamiltonianSE3):
            raise TypeError("HamiltonianAdapter needs a PortHamiltonianSE3 model")
        self.model = model
        self.version = version
        self.refresh()

    def refresh(self) -> None:
        """Re-evaluate the cached constant terms from the current weights."""
        m = self.model
        self._dtype = next(m.parameters(), m.Lbar_M).dtype
        self._device = m.Lbar_M.device
        with torch.no_grad():
            terms = m.prepare()
            self._M = None if terms.M is None else terms.M.double().cpu().numpy()
            self._D = None if terms.D is None else terms.D.double().cpu().numpy()
            self._g = None if terms.g is None else terms.g.double().cpu().numpy()
        self._static_potential = m.potential_net is None
        grav = m.nominal.gravity_mass_kg * 9.81
        self._dVdp = np.array([0.0, 0.0, grav]) if m.nominal.gravity_mass_kg > 0 else np.zeros(3)
        self._fast = all(a is not None for a in (self._M, self._D, self._g)) and \
            self._static_potential

    def terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        """Terms at state (p (3,), R (3, 3), zeta (6,)), all float64 numpy."""
        p, R, zeta = np.asarray(p, float), np.asarray(R, float), np.asarray(zeta, float)
        if p.shape != (3,) or R.shape != (3, 3) or zeta.shape != (6,):
            raise ValueError(f"expected p (3,), R (3, 3), zeta (6,); got {p.shape}, {R.shape}, "
                             f"{zeta.shape}")
        if self._fast:
            return ModelTerms(M=self._M.copy(), D=self._D.copy(), g=self._g.copy(),
                              dV_dp=self._dVdp.copy(), dV_dR=np.zeros((3, 3)))
        return self._evaluate(p, R, zeta)

    def _evaluate(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        m = self.model
        x = torch.tensor(np.concatenate((p, R.reshape(9), zeta)), dtype=self._dtype,
                         device=self._device)
        q, z = x[:12], x[12:]
        with torch.no_grad():
            L = m.mass_factor(q) if not m.constant_mass else m.mass_factor()
            M = L @ L.T
            # One state: the exact top eigenvalue (eigvalsh) costs less than 30 power
            # iterations and is what they converge to.
            D = m.bound_damping(m.raw_damping(q, M @ z) if not m.constant_damping
                                else m.raw_damping(), L, exact=True)
            g = m.gain(q) if not m.constant_gain else m.gain()
            dVdp, dVdR = m.potential_gradient(q, create_graph=False)
        out = lambda t: t.detach().double().cpu().numpy()  # noqa: E731
        return ModelTerms(M=out(M), D=out(D), g=out(g), dV_dp=out(dVdp), dV_dR=out(dVdR))
