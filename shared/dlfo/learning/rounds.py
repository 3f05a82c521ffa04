"""A training round's request and result, as they cross from the learner service to its worker.

Both are frozen pydantic models of plain data (numbers, strings, lists, bytes); they cross
the process boundary as JSON text (:meth:`RoundRequest.to_wire`, :meth:`RoundResult.to_wire`,
bytes as base64), so what the other process unpickles is a ``str`` and nothing else, and
each side validates what it receives (:meth:`from_wire`: a ValueError naming the field).
The offline trainer (``dlfo train``) scores its model with the same :class:`HeldoutScores`.

This module imports no numerical stack: the service process reads it without torch.
"""

from __future__ import annotations

from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from dlfo.learning import metrics as names


class _Plain(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_bytes="base64", val_json_bytes="base64",
                              ser_json_inf_nan="constants")

    def to_wire(self) -> str:
        """JSON text (non-finite floats as ``NaN``/``Infinity``, bytes as base64)."""
        return self.model_dump_json()

    @classmethod
    def from_wire(cls, text: str | bytes) -> Self:
        """The model from :meth:`to_wire`'s text; ValueError naming the fields that are
        missing, unknown or of the wrong type."""
        try:
            return cls.model_validate_json(text)
        except ValidationError as exc:
            fields = ", ".join(".".join(str(p) for p in e["loc"]) + f" ({e['msg']})" for e in exc.errors())
            raise ValueError(f"bad {cls.__name__}: {fields}") from None


class RoundRequest(_Plain):
    """What the service asks of one round.

    Attributes:
        config: the config tree, as ``DlfoConfig.model_dump(mode="json")``.
        snapshot: path of the round's encoded snapshot of the data window.
        min_trajectories: complete trajectories the round needs (the minimum-data rule).
        dump: path for the data set's arrays (``learner.dump_datasets``), or None.
        start_blob: safetensors weights to warm-start from, or None (the nominal model).
        published_blob: the published model's weights (a bar to beat), or None.
        iterations: the round's iteration budget.
        held_out: trajectories held out for the scores and the gate.
        plot_dir: where an accepted candidate's plots go, or None.
    """

    config: dict[str, Any]
    snapshot: str
    min_trajectories: int = Field(ge=1)
    dump: str | None = None
    start_blob: bytes | None = None
    published_blob: bytes | None = None
    iterations: int = Field(ge=1)
    held_out: int = Field(ge=0)
    plot_dir: str | None = None


class Diagnostic(_Plain):
    """A diagnostic the service publishes for the round."""

    code: str
    detail: str
    level: Literal["info", "warn", "error"] = "info"


class DataSeen(_Plain):
    """What a round's snapshot held, before the minimum-data rule (status fields
    :data:`~dlfo.learning.metrics.LAST_ROUND_SEEN_TRAJECTORIES` and the next two)."""

    trajectories: int = Field(ge=0)
    pairs: int = Field(ge=0)
    left_out: int = Field(default=0, ge=0)

    def status(self) -> dict[str, int]:
        return {names.LAST_ROUND_SEEN_TRAJECTORIES: self.trajectories, names.LAST_ROUND_SEEN_PAIRS: self.pairs,
                names.LAST_ROUND_LEFT_OUT: self.left_out}


class HeldoutScores(_Plain):
    """Held-out scores of the candidate, the nominal and the published model on the same
    trajectories, lower is better, in ``unit`` (see :mod:`dlfo.learning.metrics`)."""

    unit: names.Unit
    candidate: float
    nominal: float
    published: float | None = None
    trajectories: int = Field(ge=0)

    def metrics(self) -> dict[str, float]:
        """The scores by their metric names, with ``heldout_trajectories``."""
        n = names.HELDOUT[self.unit]
        out = {n.candidate: self.candidate, n.nominal: self.nominal,
               names.HELDOUT_TRAJECTORIES: float(self.trajectories)}
        if self.published is not None:
            out[n.published] = self.published
        return out


class RoundMetrics(_Plain):
    """A trained round's metrics (published as :meth:`published`)."""

    heldout: HeldoutScores
    trajectories: int = Field(ge=0)
    train_trajectories: int = Field(ge=0)
    iterations: int = Field(ge=0)
    final_loss: float
    train_wall_s: float
    intervals_with_pairs: int = Field(ge=0)
    intervals: int = Field(ge=0)

    def published(self) -> dict[str, float]:
        """The metrics by name, as ``ModelWeights.metrics`` carries them (checked by
        :func:`~dlfo.learning.metrics.check_published`)."""
        return names.check_published({
            **self.heldout.metrics(),
            names.TRAJECTORIES: float(self.trajectories), names.TRAIN_TRAJECTORIES: float(self.train_trajectories),
            names.ITERATIONS: float(self.iterations), names.FINAL_LOSS: self.final_loss,
            names.TRAIN_WALL_S: self.train_wall_s, names.INTERVALS_WITH_PAIRS: float(self.intervals_with_pairs),
            names.INTERVALS: float(self.intervals),
        })


class Candidate(_Plain):
    """A trained candidate and the gate's verdict on it.

    Attributes:
        accept: the gate lets it be published; else ``reasons`` says why not.
        usable_for_warm_start: finite and stable (a later round may start from it).
        blob: safetensors weights (empty when training diverged), ``sha256`` of them.
        architecture: the model's fingerprint ("" when diverged).
        window: the data set's time window [ns].
        round_wall_s: the round's training and scoring time [s].
    """

    accept: bool
    reasons: list[str]
    usable_for_warm_start: bool
    blob: bytes
    sha256: str
    architecture: str
    metrics: RoundMetrics
    window: tuple[int, int]
    round_wall_s: float


class WorkerMemory(_Plain):
    """The worker's memory once a round is over: resident size at rest and the round's
    peak [MiB]; None where the system does not say (off Linux)."""

    pid: int
    rss_mb: float | None = None
    peak_mb: float | None = None


class RoundResult(_Plain):
    """What one round gives back: diagnostics, what the snapshot held (None when it gave
    no data set), the candidate (None when nothing was trained) and the worker's memory."""

    diagnostics: list[Diagnostic] = Field(default_factory=list)
    seen: DataSeen | None = None
    candidate: Candidate | None = None
    memory: WorkerMemory | None = None

    @property
    def trained(self) -> bool:
        return self.candidate is not None
