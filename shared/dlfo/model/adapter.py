"""Adapter from a learned model to the controller contract (dlfo.physics.terms)."""

from __future__ import annotations

import numpy as np
import torch

from dlfo.model.fast_terms import FastTerms, Unsupported
from dlfo.model.hamiltonian import PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams, rollout
from dlfo.physics.terms import ModelTerms


class HamiltonianAdapter:
    """Implements :class:`dlfo.physics.terms.HamiltonianModelLike` for a
    :class:`PortHamiltonianSE3`.

    Constant terms (M, D, g, and dV when V is the nominal gravity or zero) are evaluated once
    and returned as cached float64 arrays (copies), so ``terms`` costs microseconds. State-
    dependent terms are evaluated per call by :class:`dlfo.model.fast_terms.FastTerms`:
    float64 numpy in closed form from weights copied out once (dV/dq by the potential
    MLP's vector-Jacobian product, the damping bound with the exact spectral radius), about
    25 us a call for state-dependent M and D networks on a 2-core machine (the torch path:
    about 0.7 ms). :meth:`reference_terms` is the torch path (``torch.no_grad``, dV by one
    autograd call), which ``terms`` also takes with ``fast=False`` or for a model the numpy
    evaluator does not reproduce (a subclass, a network other than ``Linear, Tanh, ...,
    Linear``; ``fast_path`` then says False). Call :meth:`refresh` after the model's
    weights change.

    It also offers the optional hooks of the contract: ``constant_terms``, ``batch_terms``
    (B states in one torch call) and ``predict_batch`` (the model's own rollout, which
    carries the dM/dq force that ``terms`` does not expose).

    Args:
        model: the model (its weights are snapshotted by :meth:`refresh`).
        version: version string reported to the controller.
        fast: evaluate state-dependent terms with the numpy evaluator where it applies
            (False: always the torch path).
    """

    def __init__(self, model: PortHamiltonianSE3, version: str = "learned", fast: bool = True) -> None:
        if not isinstance(model, PortHamiltonianSE3):
            raise TypeError("HamiltonianAdapter needs a PortHamiltonianSE3 model")
        self.model = model
        self.version = version
        self.fast = fast
        self.refresh()

    @property
    def fast_path(self) -> bool:
        """True when ``terms`` of a state-dependent model runs the numpy evaluator."""
        return self._numpy is not None

    def refresh(self) -> None:
        """Re-evaluate the cached constant terms from the current weights."""
        m = self.model
        self._dtype = next(m.parameters(), m.mass_term.nominal).dtype
        self._device = m.mass_term.nominal.device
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
        self._numpy: FastTerms | None = None
        self.fast_unsupported = ""
        if self.fast and not self._fast:
            try:
                self._numpy = FastTerms(m)
            except Unsupported as exc:  # the torch path serves it
                self.fast_unsupported = str(exc)

    @property
    def constant_terms(self) -> bool:
        """True when M, D and g are constant and there is no learned potential."""
        m = self.model
        return bool(m.constant_mass and m.constant_damping and m.constant_gain
                    and m.potential_net is None)

    def terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        """Terms at state (p (3,), R (3, 3), zeta (6,)), all float64 numpy."""
        f64 = np.float64
        if type(p) is not np.ndarray or p.dtype != f64:
            p = np.asarray(p, float)
        if type(R) is not np.ndarray or R.dtype != f64:
            R = np.asarray(R, float)
        if type(zeta) is not np.ndarray or zeta.dtype != f64:
            zeta = np.asarray(zeta, float)
        if p.shape != (3,) or R.shape != (3, 3) or zeta.shape != (6,):
            raise ValueError(f"expected p (3,), R (3, 3), zeta (6,); got {p.shape}, {R.shape}, "
                             f"{zeta.shape}")
        if self._fast:
            return ModelTerms(M=self._M.copy(), D=self._D.copy(), g=self._g.copy(),
                              dV_dp=self._dVdp.copy(), dV_dR=np.zeros((3, 3)))
        if self._numpy is not None:
            M, D, g, dVdp, dVdR = self._numpy.terms(p, R, zeta)
            return ModelTerms(M=M, D=D, g=g, dV_dp=dVdp, dV_dR=dVdR)
        return self._evaluate(p, R, zeta)

    def reference_terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        """``terms`` by the torch path (in the model's dtype; dV by autograd; the damping
        bound by ``eigvalsh``), whatever ``fast`` says: the reference of the numpy path."""
        p, R, zeta = np.asarray(p, float), np.asarray(R, float), np.asarray(zeta, float)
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

    def batch_terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray
                    ) -> tuple[np.ndarray, ...]:
        """Batched terms at p (B, 3) [m], R (B, 3, 3) body to world, zeta (B, 6) body twist:
        float64 M (B, 6, 6), D (B, 6, 6), g (B, 6, m), dV/dp (B, 3), dV/dR (B, 3, 3), as the
        model's own rollouts evaluate them (damping bound by power iteration)."""
        net = self.model
        B = p.shape[0]
        dtype = next(net.parameters()).dtype
        x = torch.tensor(np.concatenate((p, R.reshape(B, 9), zeta), axis=1), dtype=dtype,
                         device=net.mass_term.nominal.device)
        q, z = x[:, :12], x[:, 12:]
        with torch.no_grad():
            L = net.mass_factor(q) if not net.constant_mass else net.mass_factor().expand(B, 6, 6)
            M = L @ L.transpose(-1, -2)
            P = (M @ z.unsqueeze(-1)).squeeze(-1)
            raw = (net.raw_damping(q, P) if not net.constant_damping
                   else net.raw_damping().expand(B, 6, 6))
            D = net.bound_damping(raw, L)
            g = net.gain(q) if not net.constant_gain else net.gain().expand(B, 6, net.n_inputs)
            dVdp, dVdR = net.potential_gradient(q, create_graph=False)
        out = lambda t: t.detach().double().cpu().numpy()  # noqa: E731
        return out(M), out(D), out(g), out(dVdp), out(dVdR)

    def predict_batch(self, p0: np.ndarray, R0: np.ndarray, zeta0: np.ndarray, u: np.ndarray,
                      h: np.ndarray, substeps: int) -> tuple[np.ndarray, ...]:
        """The model's own rollout (:func:`dlfo.model.integrate.rollout`, RK4 with
        ``substeps`` steps per interval, SVD re-projection) of B rollouts of K hold
        intervals: from p0 (B, 3) [m], R0 (B, 3, 3) body to world, zeta0 (B, 6) body twist,
        inputs u (B, K, m) held over h (B, K) [s]. Computes in the model's dtype from a copy
        of the float64 inputs; returns float64 P (B, K + 1, 3), R (B, K + 1, 3, 3),
        zeta (B, K + 1, 6), the initial states at index 0."""
        net = self.model
        B, K, _ = u.shape
        dtype = next(net.parameters()).dtype
        device = net.mass_term.nominal.device
        params = IntegratorParams(substeps=substeps, reproject="svd")
        x = torch.tensor(np.concatenate((p0, R0.reshape(B, 9), zeta0), axis=1), dtype=dtype,
                         device=device)
        states = [x]
        with torch.no_grad():
            # one interval at a time: the hold intervals may differ between samples and steps
            for k in range(K):
                uk = torch.tensor(u[:, k:k + 1], dtype=dtype, device=device)
                hk = np.unique(h[:, k])
                if hk.size == 1:
                    x = rollout(net, x, uk, float(hk[0]), params)[:, -1]
                else:
                    x = torch.cat([rollout(net, x[b:b + 1], uk[b:b + 1], float(h[b, k]),
                                           params)[:, -1] for b in range(B)])
                states.append(x)
        X = torch.stack(states, 1).double().cpu().numpy()                   # (B, K + 1, 18)
        return (X[..., :3].copy(), X[..., 3:12].reshape(B, K + 1, 3, 3).copy(),
                X[..., 12:].copy())
