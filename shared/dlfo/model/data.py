"""The data set container: D trajectories of N control intervals (DLFO paper, Problem 1).

One type, :class:`TrajectorySet`, for every data set: synthetic ones
(:func:`dlfo.model.synthetic.make_dataset`), ones built from recordings
(:func:`dlfo.learning.dataset.build_trajectories`) and ones handed to the learner's
worker process. It holds numpy arrays only, and importing this module loads no torch;
:meth:`TrajectorySet.to_torch` gives the tensors the fitting loop takes.

State vectors are (18,): p (3) [m], R (9, row-major, body to world), v (3) [m/s],
omega (3) [rad/s].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch


@dataclass
class TrajectorySet:
    """Arrays of a data set of D trajectories of N intervals with up to P pairs each.

    Attributes:
        u: (D, N, m) inputs held over each interval (u is 0 where unknown, see u_mask).
        src: (D, N, P, 3) points y_n in body frame n [m].
        dst: (D, N, P, 3) their correspondences y_{n+1} in body frame n+1 [m].
        dt: sample interval [s] (the fact the recording carried, see
            :func:`dlfo.learning.dataset.recording_dt`).
        normals: (D, N, P, 3) unit normals at the targets (point-to-plane), or None.
        mask: (D, N, P) bool validity of each pair (None given: all valid).
        x0: (D, 18) initial states, or None (unknown: the identity pose at rest for
            odometry; the rollout scheme then needs states).
        stamps: (D, N + 1) int64 sample times [ns], or None (synthetic data).
        states: (D, N + 1, 18) true states (NaN where unknown), or None.
        u_mask: (D, N) bool, False where the input of an interval is unknown (lost on the
            way and not recovered; None given: all known). A rollout through an unknown
            input is meaningless, so no training window contains one.
        input_mode: what u holds, as the inputs carried it (``AppliedInput.mode`` /
            ``WheelCommand.mode``): "torque" [N m] or "velocity" (wheel-speed increments
            [rad/s]); None: not known.
        motion: (D, N, 4, 4) float64 relative poses Delta T_n = T_n^-1 T_{n+1} (body n+1 ->
            body n, translation [m]) that the scan registration estimated for each interval,
            NaN where it gave none; None: not recorded. Window starts then take the motion
            from here instead of fitting it again from the M correspondences.
        span: (D, N) int64 intervals each pair spans: the pairs of interval n are
            (y_n, y_{n+span}), their targets in body frame n + span (a LiDAR slower than
            the control loop: 2 for a 10 Hz LiDAR under a 20 Hz loop); None: all 1.
        info: counts and provenance of the data set (JSON-able).
    """

    u: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    dt: float
    normals: np.ndarray | None = None
    mask: np.ndarray | None = None
    x0: np.ndarray | None = None
    stamps: np.ndarray | None = None
    states: np.ndarray | None = None
    u_mask: np.ndarray | None = None
    input_mode: str | None = None
    motion: np.ndarray | None = None
    span: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("u", "src", "dst", "normals", "mask", "x0", "stamps", "states", "u_mask", "motion", "span"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, np.ndarray):
                raise TypeError(f"TrajectorySet.{name} must be a numpy array, got {type(value).__name__}")
        if self.u.ndim != 3:
            raise ValueError(f"TrajectorySet.u must be (D, N, m), got {self.u.shape}")
        D, N = self.u.shape[:2]
        if self.src.ndim != 4 or self.src.shape[:2] != (D, N) or self.src.shape[-1] != 3:
            raise ValueError(f"TrajectorySet.src must be (D={D}, N={N}, P, 3), got {self.src.shape}")
        P = self.src.shape[2]
        expected = {"dst": self.src.shape, "normals": self.src.shape, "mask": (D, N, P), "x0": (D, 18),
                    "stamps": (D, N + 1), "states": (D, N + 1, 18), "u_mask": (D, N), "motion": (D, N, 4, 4),
                    "span": (D, N)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is not None and value.shape != shape:
                raise ValueError(f"TrajectorySet.{name} must be {shape}, got {value.shape}")
        for name in ("mask", "u_mask"):
            value = getattr(self, name)
            if value is not None and value.dtype != np.bool_:
                raise ValueError(f"TrajectorySet.{name} must be bool, got {value.dtype}")
        if not self.dt > 0.0:
            raise ValueError(f"TrajectorySet.dt must be positive, got {self.dt}")
        if self.span is not None:
            if self.span.dtype.kind not in "iu" or (self.span < 1).any():
                raise ValueError("TrajectorySet.span must hold integers >= 1")
            self.span = self.span.astype(np.int64, copy=False)
        if self.mask is None:
            self.mask = np.ones((D, N, P), bool)
        if self.u_mask is None:
            self.u_mask = np.ones((D, N), bool)

    @property
    def n_trajectories(self) -> int:
        return int(self.u.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[1])

    @property
    def shape(self) -> tuple[int, int, int]:
        """(D, N, P)."""
        return tuple(self.src.shape[:3])  # type: ignore[return-value]

    def covered(self) -> np.ndarray:
        """(D, N) bool: the intervals that some pair spans (a pair of interval n covers n ..
        n + span - 1)."""
        with_pairs = self.mask.any(-1)
        if self.span is None:
            return with_pairs
        out = np.zeros_like(with_pairs)
        N = with_pairs.shape[1]
        for d, n in zip(*np.nonzero(with_pairs), strict=True):
            out[d, n:min(n + int(self.span[d, n]), N)] = True
        return out

    def select(self, index: slice | np.ndarray | list[int]) -> TrajectorySet:
        """The trajectories picked by ``index`` (a slice, or a boolean/integer array), with
        ``info``'s counts recomputed for them."""
        mask = self.mask[index]
        with_pairs = mask.any(-1)
        covered = self.covered()[index]
        u_mask = self.u_mask[index]
        info = dict(self.info, trajectories=int(mask.shape[0]), intervals=int(with_pairs.size),
                    pairs_used=int(with_pairs.sum()), correspondences=int(mask.sum()),
                    intervals_missing_input=int((~u_mask).sum()),
                    pair_fraction=[round(float(f), 4) for f in covered.mean(axis=1)] if covered.size else [])
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return TrajectorySet(
            u=self.u[index], src=self.src[index], dst=self.dst[index], dt=self.dt, normals=pick(self.normals),
            mask=mask, x0=pick(self.x0), stamps=pick(self.stamps), states=pick(self.states), u_mask=u_mask,
            input_mode=self.input_mode, motion=pick(self.motion), span=pick(self.span), info=info,
        )

    def split(self, held_out: int) -> tuple[TrajectorySet, TrajectorySet]:
        """(training, held-out): the last ``held_out`` trajectories are held out."""
        if not 0 < held_out < self.u.shape[0]:
            raise ValueError(f"cannot hold out {held_out} of {self.u.shape[0]} trajectories")
        k = self.u.shape[0] - held_out
        return self.select(slice(0, k)), self.select(slice(k, None))

    def arrays(self) -> dict[str, np.ndarray]:
        """Every array by name (those that are None left out): for saving, comparing and
        passing between processes (``TrajectorySet(dt=..., **arrays)`` rebuilds it)."""
        names = ("u", "src", "dst", "normals", "mask", "x0", "stamps", "states", "u_mask", "motion", "span")
        return {k: getattr(self, k) for k in names if getattr(self, k) is not None}

    def known_states(self) -> np.ndarray | None:
        """The true states when every one is known, else None (incomplete truth cannot
        supervise or score a rollout; see :meth:`complete_truth`)."""
        if self.states is None or np.isnan(self.states).any():
            return None
        return self.states

    def complete_truth(self) -> TrajectorySet | None:
        """The trajectories whose true states and inputs are all known (for an open-loop
        evaluation in metres), or None."""
        if self.states is None:
            return None
        keep = np.isfinite(self.states).all(axis=(1, 2)) & self.u_mask.all(axis=1)
        if not keep.any():
            return None
        return self.select(keep)

    def to_torch(self, dtype: torch.dtype | str | None = None,
                 device: torch.device | str | None = None) -> _Tensors:
        """The tensors the fitting loop takes: floating arrays as ``dtype`` (None: as
        stored), masks as bool, on ``device`` (None: the CPU). States are left out unless
        all are known (:meth:`known_states`), ``u_mask`` when every input is known."""
        import torch

        if isinstance(dtype, str):
            dtype = getattr(torch, dtype)
        device = torch.device("cpu") if device is None else torch.device(device)

        def floats(a: np.ndarray | None) -> torch.Tensor | None:
            return None if a is None else torch.as_tensor(a).to(device=device, dtype=dtype)

        states = self.known_states()
        return _Tensors(
            u=floats(self.u), src=floats(self.src), dst=floats(self.dst), dt=self.dt,
            mask=torch.as_tensor(self.mask).to(device), normals=floats(self.normals), x0=floats(self.x0),
            states=floats(states),
            u_mask=None if self.u_mask.all() else torch.as_tensor(self.u_mask).to(device),
            motion=floats(self.motion),
            span=None if self.span is None or (self.span == 1).all() else torch.as_tensor(self.span).to(device),
        )


@dataclass(frozen=True)
class _Tensors:
    """A :class:`TrajectorySet`'s arrays as tensors (shapes and meaning as there; ``mask``
    always given, ``states`` only when complete, ``u_mask`` None when all known)."""

    u: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    dt: float
    mask: torch.Tensor
    normals: torch.Tensor | None
    x0: torch.Tensor | None
    states: torch.Tensor | None
    u_mask: torch.Tensor | None
    motion: torch.Tensor | None = None
    span: torch.Tensor | None = None  # (D, N) int64, None when every pair spans one interval

    @property
    def n_trajectories(self) -> int:
        return int(self.u.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[1])
