"""Closed-form numpy evaluation of a :class:`PortHamiltonianSE3`'s terms at one state.

The controller asks for M, D, g, dV/dp and dV/dR at the robot's state on every tick. The
torch path (:meth:`dlfo.model.adapter.HamiltonianAdapter.reference_terms`) pays torch's
per-operation dispatch and one autograd call for dV; here the weights are copied out once,
as float64 numpy arrays, and the terms are evaluated with a handful of numpy calls:

- every residual MLP is a tanh network ``Linear, Tanh, ..., Linear`` (:func:`mlp`); its
  output scale, the structure mask, the row scales of the Cholesky off-diagonals and of g,
  and the scatter of g's learned rows are folded into the last layer, so theta (21,) of a
  Cholesky factor or the (6 m,) entries of g come out of one matrix-vector product;
- dV~/dq is the closed-form vector-Jacobian product of the potential MLP,
  ``W1^T ((1 - h1^2) * (W2^T ((1 - h2^2) * ... w_out)))`` (no autograd);
- biases ride in the matrix products: each layer's input carries a constant 1 (the next
  layer's bias is one more column), which a hidden layer regenerates itself with one extra
  row of zero weights and bias :data:`ONE_BIAS` (tanh(40) is 1.0 in float64), so a hidden
  layer costs one product and one tanh;
- the damping rate bound needs the top eigenvalue of S = L^-1 D L^-T only when
  Gershgorin's bound on it (the largest absolute row sum of S) is above the knee; below,
  the bound leaves D unchanged whatever the exact value, as the torch path does.

The evaluation is in float64 from the model's weights: it equals the torch path of a
float64 model to rounding (about 1e-15 relative) and that of a float32 model to float32
rounding. It keeps no mutable scratch state, so two threads (the control tick and the
guard's predictions) may call it at once.

State convention of :mod:`dlfo.physics.terms`: p (3,) world position [m], R (3, 3) body to
world (row-major rows r1, r2, r3 form q = (p, r1, r2, r3)), zeta (6,) = (v [m/s],
omega [rad/s]) in the body frame.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dtrtri
from torch import nn

from dlfo.model.hamiltonian import _TRIL_COLS, _TRIL_ROWS, N_TRIL, PortHamiltonianSE3
from dlfo.model.terms import NominalResidual
from dlfo.physics.params import GRAVITY_M_S2

#: Positions of the 21 Cholesky coordinates in a row-major (36,) 6x6 matrix.
_TRIL_FLAT = _TRIL_ROWS * 6 + _TRIL_COLS
_IS_DIAG = _TRIL_ROWS == _TRIL_COLS
#: Coordinates reordered diagonal first (6), then the 15 off-diagonal entries.
_ORDER = np.concatenate((np.flatnonzero(_IS_DIAG), np.flatnonzero(~_IS_DIAG)))
_ORDER_FLAT = _TRIL_FLAT[_ORDER]


class Unsupported(ValueError):
    """A model or network this evaluator does not reproduce; the text says what."""


def _array(t) -> np.ndarray:
    return t.detach().to("cpu").double().numpy().copy()


#: Bias of the extra hidden unit that carries the constant 1 (tanh of it is exactly 1.0).
ONE_BIAS = 40.0
#: The constant 1 appended to a network input.
_ONE = np.ones(1)
_ONES6 = np.ones(6)


def pack(layers: list[tuple[np.ndarray, np.ndarray]], one_at: int | None = None
         ) -> tuple[list[np.ndarray], np.ndarray]:
    """Layers [(W, b), ...] as bias-carrying matrices (see the module docstring).

    The input of the packed network is x (n_in,) with a 1 inserted at ``one_at`` (default:
    appended). Returns (hidden, last): ``h = tanh(H @ h)`` for each H of hidden (each h
    ends in the constant 1), then ``y = last @ h``.
    """
    if np.tanh(ONE_BIAS) != 1.0:  # pragma: no cover - IEEE float64 guarantees it
        raise Unsupported("tanh does not saturate to 1.0")
    W, b = layers[0]
    k = W.shape[1] if one_at is None else one_at
    mats = [np.concatenate((W[:, :k], b[:, None], W[:, k:]), axis=1)]
    for W, b in layers[1:]:
        mats.append(np.concatenate((W, b[:, None]), axis=1))
    hidden = []
    for H in mats[:-1]:
        row = np.zeros((1, H.shape[1]))
        row[0, k if not hidden else -1] = ONE_BIAS
        hidden.append(np.ascontiguousarray(np.concatenate((H, row))))
        k = -1
    return hidden, np.ascontiguousarray(mats[-1])


class NumpyMlp:
    """A tanh MLP ``Linear, Tanh, ..., Linear`` with its weights as float64 numpy arrays.

    Args:
        layers: [(W (n_out, n_in), b (n_out,)), ...]; tanh between consecutive layers.
    """

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
        if not layers:
            raise Unsupported("an MLP needs at least one layer")
        self.layers = [(np.ascontiguousarray(W, float), np.ascontiguousarray(b, float))
                       for W, b in layers]
        self.n_in = self.layers[0][0].shape[1]
        self.n_out = self.layers[-1][0].shape[0]

    @classmethod
    def from_torch(cls, net: nn.Module) -> NumpyMlp:
        """Copy the weights of an ``nn.Sequential`` of exactly ``Linear, Tanh, ..., Linear``
        (:func:`dlfo.model.terms.mlp`); raises :class:`Unsupported` for anything else."""
        if type(net) is not nn.Sequential:
            raise Unsupported(f"network {type(net).__name__} is not an nn.Sequential")
        mods = list(net)
        if len(mods) % 2 != 1:
            raise Unsupported("network is not Linear, Tanh, ..., Linear")
        layers = []
        for i, mod in enumerate(mods):
            if i % 2 == 1:
                if type(mod) is not nn.Tanh:
                    raise Unsupported(f"activation {type(mod).__name__} is not Tanh")
                continue
            if type(mod) is not nn.Linear or mod.bias is None:
                raise Unsupported(f"layer {type(mod).__name__} is not a Linear with bias")
            layers.append((_array(mod.weight), _array(mod.bias)))
        return cls(layers)

    def hidden(self, x: np.ndarray) -> np.ndarray:
        """Last hidden activation (n_hidden,) at x (n_in,) (x itself for a single layer)."""
        h = x
        for W, b in self.layers[:-1]:
            h = np.tanh(W.dot(h) + b)
        return h

    def forward(self, x: np.ndarray) -> np.ndarray:
        """y (n_out,) at x (n_in,)."""
        W, b = self.layers[-1]
        return W.dot(self.hidden(x)) + b

    def jacobian(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(y (n_out,), dy/dx (n_out, n_in)) at x (n_in,), in closed form:
        J = W_L diag(1 - h_{L-1}^2) W_{L-1} ... diag(1 - h_1^2) W_1."""
        h, J = x, np.eye(self.n_in)
        for W, b in self.layers[:-1]:
            h = np.tanh(W @ h + b)
            J = (1.0 - h * h)[:, None] * (W @ J)
        W, b = self.layers[-1]
        return W @ h + b, W @ J

    def gradient(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """(y, dy/dx (n_in,)) of a one-output MLP at x (n_in,): the vector-Jacobian product
        with the activations kept from the forward pass (one pass back, no Jacobian)."""
        if self.n_out != 1:
            raise ValueError("gradient needs a one-output MLP; use jacobian")
        hs, h = [], x
        for W, b in self.layers[:-1]:
            h = np.tanh(W.dot(h) + b)
            hs.append(h)
        W, b = self.layers[-1]
        w = W[0]
        y = float(w.dot(h) + b[0])
        for (W, _), h in zip(reversed(self.layers[:-1]), reversed(hs), strict=True):
            w = (w - w * h * h).dot(W)        # (w * (1 - h^2)) W
        return y, w


class _Factor:
    """One Cholesky factor L_bar (+) theta(s) (see ``PortHamiltonianSE3._factor``) with the
    output scale, mask and row scales folded into the MLP's last layer.

    diagonal L_ii = L_bar_ii exp(mask_i theta_i), off-diagonal L_ij = L_bar_ij +
    mask_ij theta_ij L_bar_ii, theta = theta_0 + scale net(s).
    """

    def __init__(self, term: NominalResidual, mask: np.ndarray) -> None:
        Lbar = _array(term.nominal)
        self.constant = term.net is None
        self.lbar_diag = Lbar[_TRIL_ROWS, _TRIL_COLS][_IS_DIAG]
        if term.raw is None:  # fixed at its nominal value
            self.L = Lbar
            return
        theta0 = _array(term.raw)
        if self.constant:
            self.L = self._assemble(Lbar, theta0, mask)
            return
        net = NumpyMlp.from_torch(term.net)
        lbar = Lbar[_TRIL_ROWS, _TRIL_COLS]
        if np.any(self.lbar_diag <= 0.0):
            raise Unsupported("a nominal Cholesky diagonal is not positive")
        factor = mask * np.where(_IS_DIAG, 1.0, np.diag(Lbar)[_TRIL_ROWS])
        W, b = net.layers[-1]
        # theta * mask (* L_bar_ii off the diagonal); + log L_bar_ii on the diagonal (the
        # exponent of L_bar_ii exp(.)), + L_bar_ij off it: diagonal first, then the rest
        Wl = (factor * term.scale)[:, None] * W
        bl = factor * (theta0 + term.scale * b) + np.where(_IS_DIAG, np.log(np.where(
            _IS_DIAG, lbar, 1.0)), lbar)
        self.hidden, self.last = pack(net.layers[:-1] + [(Wl[_ORDER], bl[_ORDER])], one_at=12)
        scatter = np.zeros((N_TRIL, 36))
        scatter[np.arange(N_TRIL), _ORDER_FLAT] = 1.0
        self.scatter = scatter
        self.n_state = net.n_in

    @staticmethod
    def _assemble(Lbar: np.ndarray, theta: np.ndarray, mask: np.ndarray) -> np.ndarray:
        raw = theta * mask
        lbar = Lbar[_TRIL_ROWS, _TRIL_COLS]
        rs = np.diag(Lbar)[_TRIL_ROWS]
        vals = np.where(_IS_DIAG, lbar * np.exp(np.where(_IS_DIAG, raw, 0.0)), lbar + raw * rs)
        L = np.zeros(36)
        L[_TRIL_FLAT] = vals
        return L.reshape(6, 6)

    def at(self, s: np.ndarray) -> np.ndarray:
        """L (6, 6) at the state s = (q (12,), 1, momentum (6,) for D) (the constant factor
        for a constant term)."""
        if self.constant:
            return self.L
        h = s
        for H in self.hidden:
            h = np.tanh(H.dot(h))
        y = self.last.dot(h)                     # diagonal exponents (6), off-diagonals (15)
        d = y[:6]
        np.exp(d, out=d)
        return y.dot(self.scatter).reshape(6, 6)


class FastTerms:
    """Numpy closed-form terms of a :class:`PortHamiltonianSE3` (see the module docstring).

    Built once from a model's current weights (rebuild it after they change). Raises
    :class:`Unsupported` for a model it does not reproduce exactly: a subclass of
    :class:`PortHamiltonianSE3` (it may override any term) or a residual network other than
    ``Linear, Tanh, ..., Linear``.
    """

    def __init__(self, model: PortHamiltonianSE3) -> None:
        if type(model) is not PortHamiltonianSE3:
            raise Unsupported(f"{type(model).__name__} is not PortHamiltonianSE3 itself")
        opt = model.options
        self.mass = _Factor(model.mass_term, _array(model.mask_M))
        self.damp = _Factor(model.damping_term, _array(model.mask_D))
        self.n_inputs = model.n_inputs
        self._gain(model)
        self.potential = None if model.potential_net is None else \
            pack(NumpyMlp.from_torch(model.potential_net).layers)
        grav = model.nominal.gravity_mass_kg
        self.dVdq0 = np.zeros(12)
        if grav > 0.0:
            self.dVdq0[2] = grav * GRAVITY_M_S2
        self.bound = opt.max_damping_rate
        self.knee = None if self.bound is None else opt.damping_rate_knee * self.bound
        # constant mass: L^-1 once; constant mass and damping: the bounded D once
        self.Linv = None if not self.mass.constant else np.linalg.inv(self.mass.L)
        self.M_const = None if not self.mass.constant else self.mass.L @ self.mass.L.T
        self.D_const = None
        if self.mass.constant and self.damp.constant:
            self.D_const = self._bounded(self.damp.L, self.mass.L, self.Linv)

    def _gain(self, model: PortHamiltonianSE3) -> None:
        """g = g_bar + G theta_g with the linear map G (6 m, n) of the learned rows (mirror
        signs, row scales, scatter), folded into the last layer of a state-dependent g."""
        term, opt, m = model.gain_term, model.options, model.n_inputs
        gbar = _array(term.nominal).reshape(-1)
        rows = list(opt.gain_rows)
        scale = _array(model.gain_row_scale)
        n = 0 if term.raw is None else term.raw.numel()
        G = np.zeros((6 * m, n))
        if opt.mirror_symmetric:
            signs = _array(model.mirror_signs)
            for k, r in enumerate(rows):
                G[r * m + 0, k] = signs[k] * scale[k]
                G[r * m + 1, k] = scale[k]
        else:
            for k, r in enumerate(rows):
                for j in range(m):
                    G[r * m + j, k * m + j] = scale[k]
        self.g_const = None
        self.g_net = None
        if term.raw is None:
            self.g_const = gbar.reshape(6, m)
        elif term.net is None:
            self.g_const = (gbar + G @ _array(term.raw)).reshape(6, m)
        else:
            net = NumpyMlp.from_torch(term.net)
            W, b = net.layers[-1]
            self.g_net = pack(net.layers[:-1] + [(G @ (term.scale * W),
                                                  gbar + G @ (_array(term.raw) + term.scale * b))])

    def _bounded(self, Lam: np.ndarray, L: np.ndarray, Linv: np.ndarray | None) -> np.ndarray:
        """D = Lam Lam^T scaled so that rho(M^-1 D) stays below the bound (exact top
        eigenvalue, as ``bound_damping(..., exact=True)``), M = L L^T."""
        D = Lam.dot(Lam.T)
        if self.bound is None:
            return D
        if Linv is None:
            Linv, info = dtrtri(L, lower=1)
            if info != 0:  # a singular factor: numpy says so
                Linv = np.linalg.solve(L, np.eye(6))
        A = Linv.dot(Lam)                          # L^-1 Lam
        S = A.dot(A.T)                             # L^-1 D L^-T
        knee = self.knee
        if max(abs(S).dot(_ONES6).tolist()) <= knee:  # Gershgorin: rho <= knee, D unchanged
            return D
        rho = float(np.linalg.eigvalsh(S)[-1])
        if rho <= knee:
            return D
        span = self.bound - knee
        return D * ((knee + span * np.tanh((rho - knee) / span)) / rho)

    def terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(M (6, 6), D (6, 6), g (6, m), dV/dp (3,) [N], dV/dR (3, 3) [J]), float64, new
        arrays, at p (3,) [m], R (3, 3) body to world, zeta (6,) body twist."""
        q = np.concatenate((p, R.reshape(9), _ONE))            # (p, r1, r2, r3, 1)
        if self.mass.constant:
            L, M, Linv = self.mass.L, self.M_const.copy(), self.Linv
        else:
            L = self.mass.at(q)
            M, Linv = L.dot(L.T), None
        if self.D_const is not None:
            D = self.D_const.copy()
        else:
            Lam = self.damp.L if self.damp.constant else \
                self.damp.at(np.concatenate((q, M.dot(zeta))))
            D = self._bounded(Lam, L, Linv)
        if self.g_net is None:
            g = self.g_const.copy()
        else:
            hidden, last = self.g_net
            h = q
            for H in hidden:
                h = np.tanh(H.dot(h))
            g = last.dot(h).reshape(6, self.n_inputs)
        if self.potential is None:
            return M, D, g, self.dVdq0[:3].copy(), np.zeros((3, 3))
        dVdq = self.dVdq0 + _gradient(*self.potential, q)[:12]
        return M, D, g, dVdq[:3], dVdq[3:].reshape(3, 3)


def _gradient(hidden: list[np.ndarray], last: np.ndarray, x: np.ndarray) -> np.ndarray:
    """d y / d x of a packed one-output network (:func:`pack`) at its input x (with the
    constant 1): the vector-Jacobian product, one pass back over the kept activations.
    The entry of the constant input is 0 (1 - tanh^2 of the constant unit vanishes) or
    meaningless; callers drop it."""
    hs, h = [], x
    for H in hidden:
        h = np.tanh(H.dot(h))
        hs.append(h)
    w = last[0]
    for H, h in zip(reversed(hidden), reversed(hs), strict=True):
        w = (w - w * h * h).dot(H)            # (w * (1 - h^2)) H
    return w
