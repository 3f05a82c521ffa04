"""Parameter models of the model core, light (pydantic only): the structure of the learned
residuals (:class:`ModelOptions`) and the fitting recipe (:class:`FitParams`).

The config tree embeds them (``learner.model_options`` is a :class:`ModelOptions`, and the
learner section declares its fitting fields once, through :class:`FitSettings`), so that
``import dlfo.config`` loads no torch.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

#: Robust penalty on the point residuals (``dlfo.model.loss``).
Penalty = Literal["squared", "huber", "geman_mcclure"]
#: Residual of a correspondence: point-to-point (paper) or point-to-plane (needs normals).
Residual = Literal["point", "plane"]


class ModelOptions(BaseModel):
    """Structure of the learned residuals.

    Attributes:
        mass, damping, gain: ``constant`` (learned constants) or ``state`` (learned constant
            plus ``state_residual_scale`` times an MLP of q; for D an MLP of (q, momentum)).
        block_diagonal_mass, block_diagonal_damping: no coupling between v and omega blocks.
        gain_rows: rows of g whose residual is learned (default v_x and omega_z).
        mirror_symmetric: tie left/right: g rows of mirror-even twist components get equal
            entries for both wheels, mirror-odd rows opposite ones, and M, D lose the
            even/odd couplings. Needs two inputs ordered (left, right).
        potential: learn a residual potential V~(q) (MLP); otherwise V = V_bar.
        gauge: M, D and g scaled together leave the motion unchanged. ``mass`` keeps M at
            nominal; ``mass_vx`` keeps only M_vx at nominal; ``none`` leaves the gauge free.
        max_damping_rate: soft bound [1/s] on the spectral radius of M^-1 D (RK4 at step h
            needs h * rate < 2.785, e.g. 55.7 1/s at h = 0.05 s); ``None`` disables it.
        damping_rate_knee: fraction of the bound below which D is left untouched.
        hidden, depth: MLP width and number of hidden layers for state-dependent terms.
        state_residual_scale: factor on the MLP outputs (keeps Adam's first steps small).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mass: Literal["constant", "state"] = "constant"
    damping: Literal["constant", "state"] = "constant"
    gain: Literal["constant", "state"] = "constant"
    block_diagonal_mass: bool = False
    block_diagonal_damping: bool = False
    gain_rows: tuple[int, ...] = (0, 5)
    mirror_symmetric: bool = False
    potential: bool = False
    gauge: Literal["none", "mass", "mass_vx"] = "mass_vx"
    max_damping_rate: float | None = 50.0
    damping_rate_knee: float = 0.8
    hidden: int = 32
    depth: int = 2
    state_residual_scale: float = 0.1

    @field_validator("gain_rows")
    @classmethod
    def _rows(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if len(set(value)) != len(value) or any(r < 0 or r > 5 for r in value):
            raise ValueError(f"gain_rows must be distinct indices in 0..5, got {value}")
        return tuple(sorted(value))

    @field_validator("damping_rate_knee")
    @classmethod
    def _knee(cls, value: float) -> float:
        if not 0.0 < value < 1.0:
            raise ValueError("damping_rate_knee must be in (0, 1)")
        return value


class FitSettings(BaseModel):
    """The fitting fields the learner's config section shares with :class:`FitParams`
    (declared once, here).

    Attributes:
        scheme: ``multiple_shooting`` or ``rollout`` (paper).
        window, stride: multiple-shooting window length K and start spacing [steps].
        initial_state: window starts from ``odometry`` (registration) or ``true`` states.
        odometry: the odometry's relative poses: ``registration`` takes the scan
            registration's estimate where the data carry it (a fit to whole scans) and fits
            the M correspondences elsewhere; ``pairs`` always fits the correspondences.
        supervision: ``observation`` loss or ``state`` loss (baseline).
        penalty, penalty_scale_m: robust penalty and its scale [m].
        residual: ``point`` (paper) or ``plane`` (needs normals).
        g_l1: weight of ||g||_1 against the summed data loss.
        iterations, lr: Adam iterations and initial learning rate (cosine decay).
        memory_budget_mb: memory [MiB] one training pass may take. When the estimate of
            a pass over the whole batch (:func:`dlfo.model.memory.estimate_pass_mb`, from
            windows x steps x correspondences, the state's RK stages and the model's
            networks) exceeds it, each iteration's gradient is accumulated over the fewest
            equal chunks whose estimate fits (:func:`dlfo.model.memory.plan_chunks`): the
            same gradient, at a rollout's fixed per-operation cost per further chunk.
            Otherwise the batch is trained in one pass. The default, 1024, is sized for a
            2-core robot computer with 8 GB: the paper's data set (32 trajectories of 250
            steps, 3,872 windows, about 0.2 GB) and the online learner's full window (64
            trajectories of 100 steps) train in one pass; lower it on a smaller machine.
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        dtype: ``float32`` or ``float64``.
    """

    scheme: Literal["multiple_shooting", "rollout"] = "multiple_shooting"
    window: int = Field(default=10, ge=2)
    stride: int = Field(default=2, ge=1)
    initial_state: Literal["odometry", "true"] = "odometry"
    odometry: Literal["registration", "pairs"] = "registration"
    supervision: Literal["observation", "state"] = "observation"
    residual: Residual = "point"
    penalty: Penalty = "geman_mcclure"
    penalty_scale_m: float = Field(default=0.02, gt=0)
    g_l1: float = Field(default=1e-3, ge=0)
    iterations: int = Field(default=200, ge=1)
    lr: float = Field(default=0.03, gt=0)
    memory_budget_mb: float = Field(default=1024.0, gt=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    dtype: Literal["float32", "float64"] = "float32"


class FitParams(FitSettings):
    """Training settings (defaults: the recipe that recovered a known system best).

    Besides :class:`FitSettings`:
        lr_final_fraction: cosine decay of the learning rate to lr * fraction.
        max_initial_speed, max_initial_rate: windows whose initial twist exceeds these
            [m/s, rad/s] (a failed registration) are left out.
        convergence_rtol, convergence_window: stop once the loss improved by less than this
            relative amount over the last ``convergence_window`` iterations (None: never).
        grad_clip: max gradient norm (None: off).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    lr_final_fraction: float = 0.05
    max_initial_speed: float = 5.0
    max_initial_rate: float = 6.0
    convergence_rtol: float | None = None
    convergence_window: int = 20
    grad_clip: float | None = None

    @classmethod
    def from_settings(cls, settings: FitSettings, **overrides: object) -> FitParams:
        """The fitting parameters of a config section's fitting fields (``overrides`` win)."""
        values = {name: getattr(settings, name) for name in FitSettings.model_fields}
        return cls(**(values | overrides))
