"""Control-step timing: ``run_bench(**kwargs) -> dict`` (one flat dict of measured numbers).

Measures the wall time of ``IdaPbcController.compute`` (model terms + potential + law) on
random states around the references, for the nominal constant model and for a learned-
model-like object. Without one, a small torch MLP model (M, D, g and V networks with
autograd for dV, as a learned port-Hamiltonian model evaluates them) stands in for it.
"""

from __future__ import annotations

import time

import numpy as np

from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.models import nominal_control_model
from dlfo.control.references import CircleReference, PoseGoal, Reference
from dlfo.control.so3 import exp, rot_z
from dlfo.physics.terms import HamiltonianModelLike, ModelTerms

#: Hidden width of the stand-in networks.
MLP_HIDDEN = 64
#: Default number of timed control steps per case.
DEFAULT_STEPS = 2000
#: Untimed warm-up steps per case.
WARMUP_STEPS = 50


class TorchMlpModel:
    """A network model's terms() cost: M(q), D(q, zeta), g(q), V(q) as small torch MLPs.

    q = (p, R) flattened (12,). M = L L^T + 1e-3 I from a lower-triangular output; D the
    same; g (6, 2) = nominal + residual; dV/dp, dV/dR by one autograd call. float64,
    one thread. Weights seeded; the output is physically meaningless but well-posed.
    """

    def __init__(self, seed: int = 0, version: str = "mlp-standin"):
        import torch

        self._torch = torch
        gen = torch.Generator().manual_seed(seed)
        self.version = version

        def mlp(n_in: int, n_out: int) -> torch.nn.Module:
            net = torch.nn.Sequential(
                torch.nn.Linear(n_in, MLP_HIDDEN), torch.nn.Tanh(),
                torch.nn.Linear(MLP_HIDDEN, MLP_HIDDEN), torch.nn.Tanh(),
                torch.nn.Linear(MLP_HIDDEN, n_out)).double()
            with torch.no_grad():
                for prm in net.parameters():
                    prm.copy_(0.1 * torch.randn(prm.shape, generator=gen, dtype=torch.float64))
            return net

        self._M, self._D, self._V = mlp(12, 21), mlp(18, 21), mlp(12, 1)
        self._g = mlp(12, 4)
        self._tril = torch.tril_indices(6, 6)
        self._g0 = torch.tensor(np.array(nominal_control_model().g))
        self._L0 = torch.diag(torch.tensor([4.0, 4, 4, 0.63, 0.63, 0.63], dtype=torch.float64))

    def _chol(self, out):
        L = self._torch.zeros(6, 6, dtype=self._torch.float64)
        L[self._tril[0], self._tril[1]] = out
        L = L + self._L0
        return L @ L.T + 1e-3 * self._torch.eye(6, dtype=self._torch.float64)

    def terms(self, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> ModelTerms:
        torch = self._torch
        q = torch.tensor(np.concatenate((p, R.reshape(9))), dtype=torch.float64,
                         requires_grad=True)
        V = self._V(q)[0]
        (dV,) = torch.autograd.grad(V, q)
        with torch.no_grad():
            M = self._chol(self._M(q))
            D = self._chol(self._D(torch.cat((q, torch.as_tensor(zeta)))))
            g = self._g0.clone()
            res = self._g(q)
            g[0] += res[:2]
            g[5] += res[2:]
        d = dV.numpy()
        return ModelTerms(M=M.numpy(), D=D.numpy(), g=g.numpy(), dV_dp=d[:3].copy(),
                          dV_dR=d[3:].reshape(3, 3).copy())


def _random_states(n: int, seed: int) -> list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = np.array([*rng.uniform(-3.0, 3.0, 2), 0.0])
        R = rot_z(rng.uniform(-np.pi, np.pi)) @ exp(0.01 * rng.normal(size=3))
        zeta = np.concatenate((rng.normal(size=3) * [0.5, 0.02, 0.01],
                               rng.normal(size=3) * [0.01, 0.01, 0.5]))
        out.append((float(rng.uniform(0.0, 60.0)), p, R, zeta))
    return out


def _time_steps(model: HamiltonianModelLike, ref: Reference, states: list) -> np.ndarray:
    ctrl = IdaPbcController(model)
    for t, p, R, z in states[:WARMUP_STEPS]:
        ctrl.compute(t, p, R, z, ref)
    dts = np.empty(len(states))
    for i, (t, p, R, z) in enumerate(states):
        t0 = time.perf_counter()
        ctrl.compute(t, p, R, z, ref)
        dts[i] = time.perf_counter() - t0
    return dts * 1e3


def run_bench(learned_model: HamiltonianModelLike | None = None, n_steps: int = DEFAULT_STEPS,
              seed: int = 0) -> dict[str, float | int | str]:
    """Time one control step (ms): nominal model (parking and tracking) and a learned model.

    Args:
        learned_model: a HamiltonianModelLike to time; None times :class:`TorchMlpModel`.
        n_steps: timed steps per case.
        seed: seed of the random states.
    """
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        torch = None
    states = _random_states(n_steps, seed)
    nominal = nominal_control_model()
    learned = learned_model if learned_model is not None else TorchMlpModel(seed)
    out: dict[str, float | int | str] = {"n_steps": n_steps}
    cases = {"nominal": (nominal, PoseGoal(0.5, -0.5, 0.3)),
             "nominal_tracking": (nominal, CircleReference()),
             "learned": (learned, PoseGoal(0.5, -0.5, 0.3))}
    for name, (model, ref) in cases.items():
        ms = _time_steps(model, ref, states)
        out[f"step_ms_p50_{name}"] = float(np.percentile(ms, 50))
        out[f"step_ms_p99_{name}"] = float(np.percentile(ms, 99))
    t_terms = []
    for _t, p, R, z in states[: min(n_steps, 500)]:
        t0 = time.perf_counter()
        learned.terms(p, R, z)
        t_terms.append(time.perf_counter() - t0)
    out["terms_ms_p50_learned"] = float(np.median(t_terms) * 1e3)
    out["learned_model"] = str(getattr(learned, "version", type(learned).__name__))
    return out


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run_bench()))
