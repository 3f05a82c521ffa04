"""Checkpoints in safetensors (never pickle), with an architecture fingerprint and sha256.

The safetensors header carries the model class and its options as JSON plus the
fingerprint: sha256 of the canonical JSON of (class, options, nominal, parameter and buffer
names/shapes, dtype). ``load_weights`` rebuilds the model from the header and refuses a
blob whose fingerprint or sha256 does not match.

Tensor names in the file are the format's, not necessarily the module's: the
:class:`PortHamiltonianSE3` terms are ``NominalResidual`` modules (``mass_term.raw``, ...)
but the file keeps the ``dlfo.model/1`` names (``mass_raw``, ...), see :data:`FILE_NAMES`.
So checkpoints and fingerprints written by earlier releases still load and match, and
theirs load here.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field

import torch
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from dlfo.geometry.tensor import orthogonality_error, rot_z
from dlfo.model.blackbox import BlackBoxODE
from dlfo.model.hamiltonian import RK4_STABILITY_LIMIT, ModelOptions, PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams, rollout
from dlfo.physics.nominal import NominalParams

#: Version tag of the checkpoint header layout.
FORMAT = "dlfo.model/1"
#: Default probe set of the stability check: states, horizon [steps], twist scale.
PROBE_STATES, PROBE_STEPS = 64, 40
PROBE_SPEED_M_S, PROBE_YAW_RATE_RAD_S = 1.5, 2.0
#: Probe positions span +/- this [m]; lateral slip speed up to this [m/s].
PROBE_EXTENT_M, PROBE_SLIP_M_S = 5.0, 0.1


#: PortHamiltonianSE3 module tensor name (or MLP prefix, ending in ".") -> name in the file.
FILE_NAMES = {
    "mass_term.nominal": "Lbar_M", "mass_term.raw": "mass_raw", "mass_term.net.": "mass_net.",
    "damping_term.nominal": "Lbar_D", "damping_term.raw": "damping_raw",
    "damping_term.net.": "damping_net.",
    "gain_term.nominal": "g_bar", "gain_term.raw": "gain_raw", "gain_term.net.": "gain_net.",
}
_MODULE_NAMES = {v: k for k, v in FILE_NAMES.items()}


def _rename(name: str, table: dict[str, str]) -> str:
    for old, new in table.items():
        if name == old or (old.endswith(".") and name.startswith(old)):
            return new + name[len(old):]
    return name


def _file_tensors(model: nn.Module) -> dict[str, torch.Tensor]:
    """state_dict under the checkpoint format's tensor names."""
    sd = model.state_dict()
    if not isinstance(model, PortHamiltonianSE3):
        return sd
    return {_rename(k, FILE_NAMES): v for k, v in sd.items()}


class CheckpointError(ValueError):
    """A checkpoint is malformed, tampered with, or for another architecture."""


def _config(model: nn.Module) -> dict:
    if isinstance(model, PortHamiltonianSE3):
        return {"class": "PortHamiltonianSE3", "options": model.options.model_dump(mode="json"),
                "nominal": model.nominal.model_dump(mode="json")}
    if isinstance(model, BlackBoxODE):
        lin = [m for m in model.net if isinstance(m, nn.Linear)]
        return {"class": "BlackBoxODE", "n_inputs": model.n_inputs,
                "hidden": lin[0].out_features, "depth": len(lin) - 1}
    raise CheckpointError(f"cannot checkpoint a {type(model).__name__}")


def fingerprint(model: nn.Module) -> str:
    """sha256 hex of the architecture: class, options, tensor names/shapes, dtype."""
    sd = _file_tensors(model)
    arch = {"config": _config(model), "tensors": sorted((k, list(v.shape)) for k, v in sd.items()),
            "dtype": str(next(iter(sd.values())).dtype)}
    return hashlib.sha256(json.dumps(arch, sort_keys=True).encode()).hexdigest()


def save_weights(model: nn.Module) -> bytes:
    """Serialize parameters and buffers to safetensors bytes with the architecture header."""
    tensors = {k: v.detach().cpu().contiguous() for k, v in _file_tensors(model).items()}
    meta = {"format": FORMAT, "config": json.dumps(_config(model), sort_keys=True),
            "fingerprint": fingerprint(model), "dtype": str(next(iter(tensors.values())).dtype)}
    return st_save(tensors, metadata=meta)


def weights_sha256(blob: bytes) -> str:
    """sha256 hex digest of a checkpoint blob (publish it next to the blob)."""
    return hashlib.sha256(blob).hexdigest()


def _header(blob: bytes) -> dict[str, str]:
    if len(blob) < 8:
        raise CheckpointError("checkpoint too short")
    n = int.from_bytes(blob[:8], "little")
    if n <= 0 or 8 + n > len(blob):
        raise CheckpointError("checkpoint header length is invalid")
    try:
        header = json.loads(blob[8:8 + n])
    except (ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"checkpoint header is not JSON: {exc}") from exc
    meta = header.get("__metadata__") or {}
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"not a {FORMAT} checkpoint (format={meta.get('format')!r})")
    return meta


def _build(config: dict, dtype: torch.dtype) -> nn.Module:
    if config.get("class") == "PortHamiltonianSE3":
        return PortHamiltonianSE3(NominalParams.model_validate(config["nominal"]),
                                  ModelOptions.model_validate(config["options"]), dtype=dtype)
    if config.get("class") == "BlackBoxODE":
        return BlackBoxODE(config["n_inputs"], config["hidden"], config["depth"], dtype=dtype)
    raise CheckpointError(f"unknown model class {config.get('class')!r}")


def load_weights(blob: bytes, expected_sha256: str | None = None,
                 into: nn.Module | None = None) -> nn.Module:
    """Rebuild (or fill ``into``) a model from :func:`save_weights` bytes.

    Raises:
        CheckpointError: sha256 mismatch, bad header, or fingerprint mismatch.
    """
    if expected_sha256 is not None and weights_sha256(blob) != expected_sha256:
        raise CheckpointError("checkpoint sha256 does not match the expected digest")
    meta = _header(blob)
    tensors = st_load(blob)
    floats = [t.dtype for t in tensors.values() if t.is_floating_point()]
    if not floats:
        raise CheckpointError("checkpoint holds no floating-point tensors")
    dtype = floats[0]
    model = into if into is not None else _build(json.loads(meta["config"]), dtype)
    if fingerprint(model) != meta.get("fingerprint"):
        raise CheckpointError("architecture fingerprint mismatch: the checkpoint is for a "
                              "different model structure or options")
    device = next(iter(model.state_dict().values())).device
    if isinstance(model, PortHamiltonianSE3):
        tensors = {_rename(k, _MODULE_NAMES): v for k, v in tensors.items()}
    model.load_state_dict({k: v.to(device) for k, v in tensors.items()}, strict=True)
    return model


@dataclass
class StabilityReport:
    """Result of :func:`check_stability`; ``ok`` only when every check passed."""

    ok: bool
    finite_parameters: bool
    damping_rate: float  # spectral radius of M^-1 D [1/s] (max over probes if state-dependent)
    rate_limit: float  # RK4 limit at the step size [1/s]
    finite_rollouts: bool
    max_orthogonality_error: float
    reasons: list[str] = field(default_factory=list)


@torch.no_grad()
def probe_states(n: int, seed: int, dtype: torch.dtype) -> torch.Tensor:
    """(n, 18) planar probe states: random yaw, forward speed, lateral slip and yaw rate."""
    gen = torch.Generator().manual_seed(seed)
    rnd = lambda *s: 2.0 * torch.rand(*s, generator=gen, dtype=dtype) - 1.0  # noqa: E731
    x = torch.zeros(n, 18, dtype=dtype)
    x[:, :2] = PROBE_EXTENT_M * rnd(n, 2)
    x[:, 3:12] = rot_z(math.pi * rnd(n)).reshape(n, 9)
    x[:, 12] = PROBE_SPEED_M_S * rnd(n)
    x[:, 13] = PROBE_SLIP_M_S * rnd(n)
    x[:, 17] = PROBE_YAW_RATE_RAD_S * rnd(n)
    return x


@torch.no_grad()
def check_stability(model: nn.Module, dt: float, integrator: IntegratorParams | None = None,
                    input_scale: float = 1.0, seed: int = 0) -> StabilityReport:
    """Finiteness, bounded rho(M^-1 D) for RK4 at the step, finite probe rollouts."""
    integrator = integrator or IntegratorParams()
    h = dt / integrator.substeps
    reasons: list[str] = []
    finite = all(torch.isfinite(t).all() for t in model.state_dict().values()
                 if t.is_floating_point())
    if not finite:
        reasons.append("non-finite parameters")
    dtype = next(model.parameters()).dtype
    x = probe_states(PROBE_STATES, seed, dtype).to(next(model.parameters()).device)
    rate = 0.0
    if isinstance(model, PortHamiltonianSE3):
        rate = _max_damping_rate(model, x)
    limit = RK4_STABILITY_LIMIT / h
    if (integrator.method == "rk4" and integrator.damping == "explicit"
            and not (math.isfinite(rate) and rate < limit)):
        reasons.append(f"rho(M^-1 D) = {rate:.1f} 1/s exceeds the RK4 limit {limit:.1f} 1/s")
    gen = torch.Generator().manual_seed(seed + 1)
    u = input_scale * torch.randn(PROBE_STATES, PROBE_STEPS, model.n_inputs, generator=gen,
                                  dtype=dtype).to(x.device)
    X = rollout(model, x, u, dt, integrator)
    finite_roll = bool(torch.isfinite(X).all())
    if not finite_roll:
        reasons.append("non-finite probe rollout")
    ortho = float(orthogonality_error(X[..., 3:12].reshape(*X.shape[:-1], 3, 3)).nan_to_num(
        float("inf")).max())
    return StabilityReport(ok=not reasons, finite_parameters=bool(finite), damping_rate=rate,
                           rate_limit=limit, finite_rollouts=finite_roll,
                           max_orthogonality_error=ortho, reasons=reasons)


def _max_damping_rate(model: PortHamiltonianSE3, x: torch.Tensor) -> float:
    q, zeta = x[:, :12], x[:, 12:]
    L = model.mass_factor(q) if not model.constant_mass else model.mass_factor()
    M = L @ L.transpose(-1, -2)
    P = zeta @ M.T if M.dim() == 2 else (M @ zeta.unsqueeze(-1)).squeeze(-1)
    if model.constant_damping:
        D = model.bound_damping(model.raw_damping(), L)
    else:
        D = model.bound_damping(model.raw_damping(q, P), L)
    return float(model.damping_rate(D, L, exact=True).max())
