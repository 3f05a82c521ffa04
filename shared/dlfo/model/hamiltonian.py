"""Port-Hamiltonian dynamics on SE(3) with nominal + residual terms (DLFO paper Sec. 3).

State x = (p (3), R (9, row-major so rows r1, r2, r3 follow each other), zeta = (v, omega) (6))
packed as a (..., 18) tensor: p world position [m], R body-to-world, v [m/s] and omega
[rad/s] in the body frame. q = x[..., :12] = (p, r1, r2, r3) as in the paper.

Dynamics (paper Eqs. (3)-(5)), with momentum P = M(q) zeta and H = 1/2 P^T M^-1 P + V(q):

    p_dot   = R v                       r_i_dot = r_i x omega      (i.e. R_dot = R hat(omega))
    Pv_dot  = Pv x omega - R^T dV/dp               - (D zeta)_v + (g u)_v
    Pw_dot  = Pw x omega + Pv x v + sum_i r_i x dV/dr_i - (D zeta)_w + (g u)_w

Each term is nominal + residual (paper Eq. (7)): M = (L_bar + L~)(L_bar + L~)^T, D likewise
with Lambda, V = V_bar + V~, g = g_bar + g~. M, D and g are each a
:class:`dlfo.model.terms.NominalResidual` (``mass_term``, ``damping_term``, ``gain_term``:
nominal value plus residual coordinates theta, constant or an MLP of the state); the
residuals' last layers are zero, so an untrained model equals the nominal model exactly.

Cholesky diagonals are L_ii = L_bar_ii exp(s_i): strictly positive, and d log L_ii / d s_i = 1
everywhere, so a diagonal can always grow back. A softplus diagonal softplus(s) has derivative
sigmoid(s) -> 0 as it approaches 0 (and D = Lambda Lambda^T squares that), which lets a
small nominal damping die during training and never recover.
Off-diagonals are L_ij = L_bar_ij + s_ij L_bar_ii and g rows g_bar_r + s_r max|g_bar_r|
(row-scaled, so one learning rate fits entries of very different size).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dlfo.geometry.tensor import hat
from dlfo.model.params import ModelOptions
from dlfo.model.terms import NominalResidual, mlp
from dlfo.physics.nominal import NominalParams
from dlfo.physics.params import GRAVITY_M_S2

#: Number of entries of a 6x6 lower-triangular factor.
N_TRIL = 21
#: Twist components that keep their sign under the left/right (y) mirror: v_x, v_z, omega_y.
MIRROR_EVEN = (0, 2, 4)
#: Power iterations for the spectral radius of M^-1 D (error ~ (lambda_2 / lambda_1)^(2 k)).
POWER_ITERATIONS = 30
#: Fixed-step RK4 is stable for h * lambda < 2.785 on a real negative eigenvalue -lambda.
RK4_STABILITY_LIMIT = 2.785

_TRIL_ROWS, _TRIL_COLS = np.tril_indices(6)


@dataclass
class Terms:
    """Constant terms cached per rollout: M, L (Cholesky of M), M^-1, D (bounded) (6, 6) and
    g (6, m); a field is None when that term depends on the state (all None for M(q))."""

    M: torch.Tensor | None
    L: torch.Tensor | None
    Minv: torch.Tensor | None
    D: torch.Tensor | None
    g: torch.Tensor | None


def _structure_mask(block_diagonal: bool, mirror: bool) -> np.ndarray:
    """(6, 6) 0/1 mask of the lower-triangular entries allowed by the structure options."""
    mask = np.tril(np.ones((6, 6)))
    if block_diagonal:
        mask[3:, :3] = 0.0
    if mirror:
        even = np.isin(np.arange(6), MIRROR_EVEN)
        mask *= (even[:, None] == even[None, :])
    return mask


class PortHamiltonianSE3(nn.Module):
    """Nominal + residual port-Hamiltonian model on SE(3); see the module docstring.

    Args:
        nominal: the nominal model (M_bar, D_bar, g_bar, V_bar).
        options: residual structure; defaults to :class:`ModelOptions()`.
        dtype: parameter dtype (float32 or float64).
    """

    def __init__(self, nominal: NominalParams, options: ModelOptions | None = None,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.nominal = nominal
        self.options = options or ModelOptions()
        opt = self.options
        Mbar, Dbar, gbar = nominal.arrays()
        self.n_inputs = gbar.shape[1]
        if opt.mirror_symmetric and self.n_inputs != 2:
            raise ValueError("mirror_symmetric needs two inputs ordered (left, right)")
        mask_m = _structure_mask(opt.block_diagonal_mass, opt.mirror_symmetric)
        mask_d = _structure_mask(opt.block_diagonal_damping, opt.mirror_symmetric)
        Lm, Ld = np.linalg.cholesky(Mbar), np.linalg.cholesky(Dbar)
        for name, L, mask in (("mass", Lm, mask_m), ("damping", Ld, mask_d)):
            if np.abs(L * (1.0 - mask - np.triu(np.ones((6, 6)), 1))).max() > 1e-12:
                raise ValueError(f"nominal {name} violates the requested block/mirror structure")
        if opt.gauge == "mass_vx":
            mask_m[0, 0] = 0.0
        self.register_buffer("mask_M", torch.tensor(mask_m[_TRIL_ROWS, _TRIL_COLS], dtype=dtype))
        self.register_buffer("mask_D", torch.tensor(mask_d[_TRIL_ROWS, _TRIL_COLS], dtype=dtype))
        scatter = np.zeros((N_TRIL, 36))
        scatter[np.arange(N_TRIL), _TRIL_ROWS * 6 + _TRIL_COLS] = 1.0
        self.register_buffer("tril_scatter", torch.tensor(scatter, dtype=dtype))
        self.register_buffer("is_diag", torch.tensor(_TRIL_ROWS == _TRIL_COLS, dtype=dtype))
        self.register_buffer("row_of", torch.tensor(_TRIL_ROWS, dtype=torch.long))
        self._build_terms(Lm, Ld, gbar, dtype)

    # ------------------------------------------------------------------ construction
    def _build_terms(self, Lm: np.ndarray, Ld: np.ndarray, gbar: np.ndarray,
                     dtype: torch.dtype) -> None:
        """M, D, g as nominal + residual: constant theta always (none for M under the
        ``mass`` gauge); in ``state`` mode an MLP adds a scaled variation (of q for M and g,
        of (q, momentum) for D)."""
        opt = self.options
        h, d, k = opt.hidden, opt.depth, opt.state_residual_scale

        def term(nominal: np.ndarray, n: int | None, mode: str, n_state: int) -> NominalResidual:
            return NominalResidual(torch.tensor(nominal, dtype=dtype), n,
                                   n_state if mode == "state" else None, h, d, k, dtype)

        n_mass = None if opt.gauge == "mass" else N_TRIL
        self.mass_term = term(Lm, n_mass, opt.mass, 12)
        self.damping_term = term(Ld, N_TRIL, opt.damping, 18)
        n_rows = len(opt.gain_rows)
        n_gain = n_rows if opt.mirror_symmetric else n_rows * self.n_inputs
        self.gain_term = term(gbar, n_gain, opt.gain, 12)
        self.potential_net = mlp(12, 1, h, d).to(dtype) if opt.potential else None
        signs = [1.0 if r in MIRROR_EVEN else -1.0 for r in opt.gain_rows]
        self.register_buffer("mirror_signs", torch.tensor(signs, dtype=dtype))
        # residual of row r is raw * (largest |g_bar| entry of row r): relative steps
        gbar = self.gain_term.nominal.abs()
        fallback = gbar.max().clamp_min(1.0)
        scale = [float(gbar[r].max()) if gbar[r].max() > 0 else float(fallback)
                 for r in opt.gain_rows]
        self.register_buffer("gain_row_scale", torch.tensor(scale, dtype=dtype))

    @property
    def constant_mass(self) -> bool:
        return self.mass_term.constant

    @property
    def constant_damping(self) -> bool:
        return self.damping_term.constant

    @property
    def constant_gain(self) -> bool:
        return self.gain_term.constant

    @property
    def uses_momentum_state(self) -> bool:
        """Rollouts integrate (q, P) instead of (q, zeta) when M depends on q."""
        return not self.constant_mass

    # ------------------------------------------------------------------ terms
    def _factor(self, term: NominalResidual, s: torch.Tensor | None, mask: torch.Tensor
                ) -> torch.Tensor:
        """Lower-triangular factor L_bar (+) theta(s): theta (..., 21) -> (..., 6, 6)."""
        Lbar, raw = term.nominal, term.residual(s)
        if raw is None:
            return Lbar
        raw = raw * mask
        lbar = Lbar[_TRIL_ROWS, _TRIL_COLS]  # (21,)
        row_scale = torch.diagonal(Lbar)[self.row_of]  # (21,)
        vals = torch.where(self.is_diag.bool(), lbar * torch.exp(raw), lbar + raw * row_scale)
        return (vals @ self.tril_scatter).reshape(*vals.shape[:-1], 6, 6)

    def mass_factor(self, q: torch.Tensor | None = None) -> torch.Tensor:
        """Cholesky factor of M: (6, 6) if constant, else (..., 6, 6) for q (..., 12)."""
        if not self.constant_mass and q is None:
            raise ValueError("state-dependent mass needs q")
        return self._factor(self.mass_term, q, self.mask_M)

    def mass(self, q: torch.Tensor | None = None) -> torch.Tensor:
        """Generalized mass M = L L^T, (6, 6) or (..., 6, 6)."""
        L = self.mass_factor(q)
        return L @ L.transpose(-1, -2)

    def raw_damping(self, q: torch.Tensor | None = None, P: torch.Tensor | None = None
                    ) -> torch.Tensor:
        """D before the rate bound: (6, 6), or (..., 6, 6) from q (..., 12), P (..., 6)."""
        s = None
        if not self.constant_damping:
            if q is None or P is None:
                raise ValueError("state-dependent damping needs q and momentum")
            s = torch.cat((q, P), -1)
        Lam = self._factor(self.damping_term, s, self.mask_D)
        return Lam @ Lam.transpose(-1, -2)

    def damping_rate(self, D: torch.Tensor, L: torch.Tensor, exact: bool = False) -> torch.Tensor:
        """Spectral radius of M^-1 D [1/s] from D and the Cholesky factor L of M.

        M^-1 D is similar to the symmetric S = L^-1 D L^-T. By default the top eigenvector is
        found by power iteration without gradient and rho is its Rayleigh quotient (whose
        gradient is the exact eigenvalue derivative); batched ``eigh`` in float32 fails on
        the repeated eigenvalues typical of D. ``exact`` uses ``eigvalsh`` in float64.
        """
        A = torch.linalg.solve_triangular(L, D, upper=False)  # L^-1 D
        S = torch.linalg.solve_triangular(L, A.transpose(-1, -2), upper=False)  # L^-1 D L^-T
        S = 0.5 * (S + S.transpose(-1, -2))
        if exact:
            return torch.linalg.eigvalsh(S.double())[..., -1].to(S.dtype)
        with torch.no_grad():
            v = torch.linspace(1.0, 0.5, 6, dtype=S.dtype, device=S.device).expand(*S.shape[:-1])
            for _ in range(POWER_ITERATIONS):
                v = (S @ v.unsqueeze(-1)).squeeze(-1)
                v = v / v.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(S.dtype).tiny)
        return (v * (S @ v.unsqueeze(-1)).squeeze(-1)).sum(-1)

    def bound_damping(self, D: torch.Tensor, L: torch.Tensor, exact: bool = False) -> torch.Tensor:
        """Scale D so that rho(M^-1 D) stays below ``max_damping_rate`` (smooth, C1).

        Unchanged while rho <= knee * bound; above, rho is mapped to
        knee + (bound - knee) tanh((rho - knee) / (bound - knee)). ``exact`` as in
        :meth:`damping_rate` (one state at a time: faster than the power iteration).
        """
        bound = self.options.max_damping_rate
        if bound is None:
            return D
        knee = self.options.damping_rate_knee * bound
        rho = self.damping_rate(D, L, exact=exact)
        capped = knee + (bound - knee) * torch.tanh((rho - knee) / (bound - knee))
        scale = torch.where(rho > knee, capped / rho.clamp_min(knee), torch.ones_like(rho))
        return D * scale[..., None, None]

    def gain(self, q: torch.Tensor | None = None) -> torch.Tensor:
        """Input gain g = g_bar + g~: (6, m), or (..., 6, m) when state-dependent."""
        if not self.constant_gain and q is None:
            raise ValueError("state-dependent gain needs q")
        raw = self.gain_term.residual(q)
        rows = list(self.options.gain_rows)
        if self.options.mirror_symmetric:
            # (..., n_rows, 2): even rows (a, a), odd rows (-a, a) for inputs (left, right)
            res = torch.stack((raw * self.mirror_signs, raw), -1)
        else:
            res = raw.reshape(*raw.shape[:-1], len(rows), self.n_inputs)
        res = res * self.gain_row_scale.unsqueeze(-1)
        full = torch.zeros(*res.shape[:-2], 6, self.n_inputs, dtype=res.dtype, device=res.device)
        full[..., rows, :] = res
        return self.gain_term.nominal + full

    def potential(self, q: torch.Tensor) -> torch.Tensor:
        """V(q) [J], (..., 12) -> (...,)."""
        V = torch.zeros_like(q[..., 0])
        if self.nominal.gravity_mass_kg > 0.0:
            V = V + self.nominal.gravity_mass_kg * GRAVITY_M_S2 * q[..., 2]
        if self.potential_net is not None:
            V = V + self.potential_net(q)[..., 0]
        return V

    def potential_gradient(self, q: torch.Tensor, create_graph: bool
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """(dV/dp (..., 3), dV/dR (..., 3, 3)); analytic for V_bar, one autograd call for V~."""
        dVdq = torch.zeros_like(q)
        if self.nominal.gravity_mass_kg > 0.0:
            dVdq = dVdq + torch.tensor([0.0, 0.0, self.nominal.gravity_mass_kg * GRAVITY_M_S2]
                                       + [0.0] * 9, dtype=q.dtype, device=q.device)
        if self.potential_net is not None:
            with torch.enable_grad():
                qq = q if q.requires_grad else q.detach().requires_grad_(True)
                V = self.potential_net(qq)[..., 0].sum()
                dVdq = dVdq + torch.autograd.grad(V, qq, create_graph=create_graph)[0]
        return dVdq[..., :3], dVdq[..., 3:].reshape(*q.shape[:-1], 3, 3)

    @property
    def has_potential(self) -> bool:
        return self.nominal.gravity_mass_kg > 0.0 or self.potential_net is not None

    def prepare(self) -> Terms:
        """Evaluate the constant terms once (per rollout) so the vector field reuses them."""
        L = self.mass_factor() if self.constant_mass else None
        if L is None:
            return Terms(M=None, L=None, Minv=None, D=None, g=None)
        M = L @ L.T
        Minv = torch.cholesky_inverse(L)
        D = self.bound_damping(self.raw_damping(), L) if self.constant_damping else None
        g = self.gain() if self.constant_gain else None
        return Terms(M=M, L=L, Minv=Minv, D=D, g=g)

    # ------------------------------------------------------------------ dynamics
    def damping(self, q: torch.Tensor, P: torch.Tensor, L: torch.Tensor, terms: Terms
                ) -> torch.Tensor:
        """Bounded D at (q, P): the cached constant or (..., 6, 6)."""
        if terms.D is not None:
            return terms.D
        return self.bound_damping(self.raw_damping(q, P), L)

    def port_hamiltonian(self, q: torch.Tensor, zeta: torch.Tensor, P: torch.Tensor,
                         dHdq: torch.Tensor | None, u: torch.Tensor, L: torch.Tensor,
                         terms: Terms, include_damping: bool = True
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """Port-Hamiltonian dynamics on SE(3), paper Eq. (3): (q_dot, P_dot).

        The three state forms (:meth:`f`, and :meth:`ode_rhs` in (q, zeta) or (q, P)) differ
        only in how they get zeta, P and dH/dq; the dynamics themselves are this function:

            p_dot   = R v                       R_dot = R hat(omega)   (r_i_dot = r_i x omega)
            Pv_dot  = Pv x omega - R^T dH/dp                 - (D zeta)_v + (g u)_v
            Pw_dot  = Pw x omega + Pv x v + sum_i r_i x dH/dr_i - (D zeta)_w + (g u)_w

        with D = D(q, P) (bounded, see :meth:`bound_damping`) and g = g(q).

        Args:
            q: (..., 12) configuration (p, r1, r2, r3): p world position [m], r_i the rows
                of R (body-to-world, row-major).
            zeta: (..., 6) body twist (v [m/s], omega [rad/s]) = dH/dP.
            P: (..., 6) body momentum (Pv, Pw) = M(q) zeta.
            dHdq: (..., 12) dH/dq at fixed P as (dH/dp (world frame, [N]), dH/dr1, dH/dr2,
                dH/dr3), or None when H has no q part (then those terms vanish).
            u: (..., m) input.
            L: Cholesky factor of M, (6, 6) or (..., 6, 6): the damping rate bound uses it.
            terms: constants from :meth:`prepare`; D and g are evaluated at (q, P) where
                they are not cached there.
            include_damping: False drops the - D zeta term.

        Returns:
            q_dot (..., 12) as (p_dot, R_dot row-major) and P_dot (..., 6) in the body frame.
        """
        R = q[..., 3:].reshape(*q.shape[:-1], 3, 3)
        v, w = zeta[..., :3], zeta[..., 3:]
        pdot = (R @ v.unsqueeze(-1)).squeeze(-1)
        Rdot = (R @ hat(w)).reshape(*q.shape[:-1], 9)
        qdot = torch.cat((pdot, Rdot), -1)

        Pv, Pw = P[..., :3], P[..., 3:]
        fv = torch.linalg.cross(Pv, w, dim=-1)  # (..., 3)
        fw = torch.linalg.cross(Pw, w, dim=-1) + torch.linalg.cross(Pv, v, dim=-1)
        if dHdq is not None:
            dHdp = dHdq[..., :3]
            dHdR = dHdq[..., 3:].reshape(*dHdq.shape[:-1], 3, 3)
            fv = fv - torch.einsum("...ji,...j->...i", R, dHdp)  # - R^T dH/dp
            fw = fw + torch.linalg.cross(R, dHdR, dim=-1).sum(-2)  # sum_i r_i x dH/dr_i
        Pdot = torch.cat((fv, fw), -1)
        if include_damping:
            Pdot = Pdot - _matvec(self.damping(q, P, L, terms), zeta)
        g = terms.g if terms.g is not None else self.gain(q)
        return qdot, Pdot + _matvec(g, u)

    def _rhs_velocity(self, x: torch.Tensor, u: torch.Tensor, terms: Terms,
                      include_damping: bool, create_graph: bool) -> torch.Tensor:
        """x_dot for constant M, state (q, zeta): P = M zeta, dH/dq = dV/dq (M constant),
        zeta_dot = M^-1 P_dot."""
        q, zeta = x[..., :12], x[..., 12:]
        P = zeta @ terms.M.T  # (..., 6)
        dHdq = None
        if self.has_potential:
            dVdp, dVdR = self.potential_gradient(q, create_graph)
            dHdq = torch.cat((dVdp, dVdR.flatten(-2)), -1)
        qdot, Pdot = self.port_hamiltonian(q, zeta, P, dHdq, u, terms.L, terms, include_damping)
        return torch.cat((qdot, Pdot @ terms.Minv.T), -1)

    def _rhs_momentum(self, xs: torch.Tensor, u: torch.Tensor, terms: Terms,
                      include_damping: bool, create_graph: bool) -> torch.Tensor:
        """(q_dot, P_dot) for state (q, P) with M(q): zeta = M(q)^-1 P = dH/dP, and dH/dq at
        fixed P from one autograd call of H = 1/2 P^T M(q)^-1 P + V(q)."""
        with torch.enable_grad():
            q = xs[..., :12]
            if not q.requires_grad:
                q = q.detach().requires_grad_(True)
            P = xs[..., 12:]
            L = self.mass_factor(q)
            zeta = torch.cholesky_solve(P.unsqueeze(-1), L).squeeze(-1)  # dH/dP
            H = 0.5 * (P * zeta).sum(-1) + self.potential(q)
            dHdq = torch.autograd.grad(H.sum(), q, create_graph=create_graph)[0]
        if not create_graph:
            zeta, L, q = zeta.detach(), L.detach(), q.detach()
        qdot, Pdot = self.port_hamiltonian(q, zeta, P, dHdq, u, L, terms, include_damping)
        return torch.cat((qdot, Pdot), -1)

    def ode_rhs(self, xs: torch.Tensor, u: torch.Tensor, terms: Terms,
                include_damping: bool = True) -> torch.Tensor:
        """Vector field of the ODE state used by rollouts (see :meth:`to_ode_state`)."""
        create_graph = torch.is_grad_enabled()
        if self.uses_momentum_state:
            return self._rhs_momentum(xs, u, terms, include_damping, create_graph)
        return self._rhs_velocity(xs, u, terms, include_damping, create_graph)

    def to_ode_state(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., 18) -> ODE state: x itself (constant M) or (q, P = M(q) zeta)."""
        if not self.uses_momentum_state:
            return x
        q = x[..., :12]
        P = _matvec(self.mass(q), x[..., 12:])
        return torch.cat((q, P), -1)

    def from_ode_state(self, xs: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`to_ode_state`."""
        if not self.uses_momentum_state:
            return xs
        q = xs[..., :12]
        zeta = torch.cholesky_solve(xs[..., 12:].unsqueeze(-1), self.mass_factor(q)).squeeze(-1)
        return torch.cat((q, zeta), -1)

    def damp_exact(self, xs: torch.Tensor, h: float, terms: Terms) -> torch.Tensor:
        """Apply the damping flow alone over h with D frozen at xs: zeta <- expm(-h M^-1 D) zeta.

        Unconditionally stable; used by the implicit-damping (split) integrator.
        """
        q = xs[..., :12]
        if self.uses_momentum_state:
            L = self.mass_factor(q)
            P = xs[..., 12:]
            D = self.damping(q, P, L, terms)
            A = torch.cholesky_solve(D.transpose(-1, -2), L).transpose(-1, -2)  # D M^-1
            return torch.cat((q, _matvec(torch.linalg.matrix_exp(-h * A), P)), -1)
        zeta = xs[..., 12:]
        D = self.damping(q, zeta @ terms.M.T, terms.L, terms)
        A = terms.Minv @ D  # M^-1 D
        return torch.cat((q, _matvec(torch.linalg.matrix_exp(-h * A), zeta)), -1)

    def f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x_dot = f(x, u) in the (q, zeta) state, batched: x (..., 18), u (..., m) -> (..., 18).

        Constant M: zeta_dot = M^-1 P_dot. State-dependent M: P = M(q) zeta,
        zeta_dot = M^-1 (P_dot - M_dot zeta), with dH/dq at fixed P from one autograd call
        (dH/dq = dV/dq - 1/2 zeta^T dM/dq zeta) and M_dot from one forward-mode jvp along
        q_dot; (q_dot, P_dot) from :meth:`port_hamiltonian`.
        """
        x, u = _broadcast(x, u)
        if not self.uses_momentum_state:
            return self._rhs_velocity(x, u, self.prepare(), True, torch.is_grad_enabled())
        create_graph = torch.is_grad_enabled()
        terms = self.prepare()
        with torch.enable_grad():
            q = x[..., :12]
            if not q.requires_grad:
                q = q.detach().requires_grad_(True)
            zeta = x[..., 12:]
            L = self.mass_factor(q)
            M = L @ L.transpose(-1, -2)
            E = self.potential(q) - 0.5 * (zeta * _matvec(M, zeta.detach())).sum(-1)
            dHdq = torch.autograd.grad(E.sum(), q, create_graph=True)[0]
        P = _matvec(M, zeta)
        qdot, Pdot = self.port_hamiltonian(q, zeta, P, dHdq, u, L, terms)
        _, Mdot = torch.func.jvp(self.mass, (q,), (qdot,))
        rhs = (Pdot - _matvec(Mdot, zeta)).unsqueeze(-1)
        out = torch.cat((qdot, torch.cholesky_solve(rhs, L).squeeze(-1)), -1)
        return out if create_graph else out.detach()

    def hamiltonian(self, x: torch.Tensor) -> torch.Tensor:
        """H = 1/2 zeta^T M zeta + V(q) [J], x (..., 18) -> (...,)."""
        q, zeta = x[..., :12], x[..., 12:]
        M = self.mass(q) if not self.constant_mass else self.mass()
        return 0.5 * (zeta * _matvec(M, zeta)).sum(-1) + self.potential(q)

    def identifiable(self, x: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Gauge-free quantities M^-1 g (6, m) and M^-1 D (6, 6) (at state x if state-dependent)."""
        if x is None:
            if not (self.constant_mass and self.constant_damping and self.constant_gain):
                raise ValueError("state-dependent terms need a state x")
            terms = self.prepare()
            return {"Minv_g": terms.Minv @ terms.g, "Minv_D": terms.Minv @ terms.D}
        q, zeta = x[..., :12], x[..., 12:]
        L = self.mass_factor(q) if not self.constant_mass else self.mass_factor()
        M = L @ L.transpose(-1, -2)
        D = self.bound_damping(self.raw_damping(q, _matvec(M, zeta)), L)
        g = self.gain(q)
        return {"Minv_g": torch.cholesky_solve(g, L), "Minv_D": torch.cholesky_solve(D, L)}


def _matvec(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """A (k, n) or (..., k, n) times x (..., n) -> (..., k)."""
    if A.dim() == 2:
        return x @ A.T
    return (A @ x.unsqueeze(-1)).squeeze(-1)


def _broadcast(x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if x.shape[-1] != 18:
        raise ValueError(f"state must have last dimension 18 (p, R, zeta), got {tuple(x.shape)}")
    shape = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    return x.expand(*shape, 18), u.expand(*shape, u.shape[-1])
