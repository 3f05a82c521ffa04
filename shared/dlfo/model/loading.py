"""Loading a learned model for the control law: one path for pushed weights and model files.

:func:`load_control_model` rebuilds a model from :func:`dlfo.model.checkpoint.save_weights`
bytes and verifies it before anything drives with it: the sha256 and the architecture
fingerprint when they are given, finite weights and bounded damping with finite probe
rollouts (:func:`dlfo.model.checkpoint.check_stability` at the control step), then wraps
it as a :class:`dlfo.model.adapter.HamiltonianAdapter` and checks that its terms are
finite with a positive-definite M at rest and in motion. Every failure is a
:class:`ModelRejected` that says why.

:func:`selectable_model` is the rule for what an operator may name as the model to load.

Importing this module does not load torch; the first load does.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from dlfo.model.adapter import HamiltonianAdapter
    from dlfo.physics.terms import HamiltonianModelLike

#: Models chosen by name; anything else must be a file under the model folder.
NAMED_MODELS = ("nominal", "latest", "oracle")
MODEL_SUFFIX = ".safetensors"

#: Body twists (v [m/s], w [rad/s], (6,)) at which a loaded model's terms are probed.
PROBE_TWISTS = (np.zeros(6), np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.8]))


class WeightsLike(Protocol):
    """A ``model/weights`` message: the learner's version, the checkpoint's sha256 and
    architecture fingerprint, and its bytes as a uint8 array."""

    version: int
    sha256: str
    architecture: str
    blob: np.ndarray


class ModelRejected(ValueError):
    """A model that failed verification.

    ``subject`` names it (``weights v3``, a file path), ``reason`` says why;
    ``str()`` is ``"<subject>: <reason>"`` (just the reason without a subject).
    """

    def __init__(self, reason: str, subject: str = "") -> None:
        self.subject, self.reason = subject, reason
        super().__init__(f"{subject}: {reason}" if subject else reason)


def load_control_model(blob: bytes, dt: float, *, subject: str, version: str,
                       expected_sha256: str | None = None, architecture: str | None = None,
                       expected_architecture: str = "") -> HamiltonianAdapter:
    """Load, verify and wrap a model for the control law.

    Args:
        blob: the checkpoint bytes.
        dt: the control period [s] the stability check uses.
        subject: how messages name the model (``weights v3``, a path).
        version: the version string the wrapped model reports (``v3``, a file's stem).
        expected_sha256: the digest the bytes must have (None: not checked).
        architecture: the fingerprint the sender claims; it must equal the weights' own
            and ``expected_architecture`` (when that is not empty).

    Raises:
        ModelRejected: the bytes do not load, or the model fails a check.
    """
    from dlfo.model.adapter import HamiltonianAdapter
    from dlfo.model.checkpoint import CheckpointError, check_stability, fingerprint, load_weights

    if architecture is not None and expected_architecture and architecture != expected_architecture:
        raise ModelRejected(f"architecture {architecture!r} is not the expected {expected_architecture!r}", subject)
    try:
        model = load_weights(blob, expected_sha256=expected_sha256)
    except (CheckpointError, ValueError, KeyError, RuntimeError) as exc:
        raise ModelRejected(str(exc), subject) from None
    if architecture is not None and fingerprint(model) != architecture:
        raise ModelRejected("the architecture named with the weights differs from the weights' own", subject)
    try:
        report = check_stability(model, dt)
    except (ValueError, RuntimeError) as exc:  # e.g. an eigen-solver failing on non-finite weights
        raise ModelRejected(f"fails the stability check: {exc}", subject) from None
    if not report.ok:
        raise ModelRejected(f"fails the stability check: {'; '.join(report.reasons)}", subject)
    try:
        adapted = HamiltonianAdapter(model, version=version)
    except TypeError as exc:  # e.g. a black-box model: no port-Hamiltonian terms to control with
        raise ModelRejected(str(exc), subject) from None
    probe_terms(adapted, subject)
    return adapted


def load_pushed_model(weights: WeightsLike, dt: float, expected_architecture: str = "") -> HamiltonianAdapter:
    """:func:`load_control_model` on a ``model/weights`` message, named ``weights v<version>``."""
    return load_control_model(weights.blob.tobytes(), dt, subject=f"weights v{weights.version}",
                              version=f"v{weights.version}", expected_sha256=weights.sha256,
                              architecture=weights.architecture, expected_architecture=expected_architecture)


def load_model_file(path: str | Path, dt: float) -> HamiltonianAdapter:
    """:func:`load_control_model` on a file, named by its stem; an unreadable file raises OSError."""
    path = Path(path)
    return load_control_model(path.read_bytes(), dt, subject=str(path), version=path.stem)


def probe_terms(model: HamiltonianModelLike, subject: str = "") -> None:
    """Finite, well-shaped terms at the origin at :data:`PROBE_TWISTS`, or :class:`ModelRejected`."""
    for zeta in PROBE_TWISTS:
        t = model.terms(np.zeros(3), np.eye(3), zeta)
        for name in ("M", "D", "g", "dV_dp", "dV_dR"):
            if not np.all(np.isfinite(getattr(t, name))):
                raise ModelRejected(f"model term {name} is not finite on a probe state", subject)
        if np.linalg.eigvalsh(0.5 * (t.M + t.M.T)).min() <= 0:
            raise ModelRejected("model mass matrix is not positive definite on a probe state", subject)


def selectable_model(choice: str, model_dir: str | Path, *, allow_oracle: bool) -> str:
    """What an operator may load: ``nominal``, ``latest``, ``oracle`` (when allowed) or a
    ``.safetensors`` file that resolves (links followed) inside ``model_dir``.

    Returns the name, or the resolved file path; raises :class:`ModelRejected` saying why.
    """
    if choice in NAMED_MODELS:
        if choice == "oracle" and not allow_oracle:
            raise ModelRejected("the oracle model exists only in simulation (controller.allow_oracle=false)")
        return choice
    allowed = f"choose {', '.join(NAMED_MODELS[:-1])}{', oracle' if allow_oracle else ''} or a " \
              f"{MODEL_SUFFIX} file under {model_dir}"
    if not choice or any(ord(c) < 32 for c in choice):
        raise ModelRejected(f"not a model name or file; {allowed}")
    root = Path(model_dir).resolve()
    try:
        path = Path(choice).resolve(strict=True)
    except (OSError, RuntimeError):
        raise ModelRejected(f"no such file; {allowed}") from None
    if not path.is_relative_to(root):
        raise ModelRejected(f"outside the model directory {root}; {allowed}")
    if not path.is_file() or path.suffix != MODEL_SUFFIX:
        raise ModelRejected(f"not a {MODEL_SUFFIX} file; {allowed}")
    return str(path)
