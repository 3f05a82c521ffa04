"""Typed exceptions of the registration core.

Every input problem raises a subclass of :class:`RegistrationError`, so a service can catch
the family with one ``except`` and still tell the cases apart.
"""

from __future__ import annotations


class RegistrationError(ValueError):
    """Base class of every error raised by :mod:`dlfo.registration`."""


class InvalidCloudError(RegistrationError):
    """A point array has the wrong type, rank or shape (e.g. not ``(N, 3)``)."""


class EmptyCloudError(RegistrationError):
    """A cloud is empty, or has fewer points than a step needs.

    Attributes:
        stage: the processing step that found the cloud too small (e.g. ``"finite"``).
        count: number of points left.
        required: minimum number of points that step needs.
    """

    def __init__(self, stage: str, count: int, required: int) -> None:
        self.stage = stage
        self.count = int(count)
        self.required = int(required)
        super().__init__(
            f"point cloud too small after '{stage}': {self.count} points, "
            f"at least {self.required} required"
        )


class TooFewPointsError(EmptyCloudError):
    """A non-empty cloud has fewer points than a step needs (a kind of empty cloud)."""


class InvalidTransformError(RegistrationError):
    """A 4x4 transform is not a finite rigid transform (bad shape, NaN, non-orthonormal R)."""


class PointCloud2Error(RegistrationError):
    """A ``sensor_msgs/msg/PointCloud2`` message is malformed; the message names the problem."""


class UnknownMethodError(RegistrationError, KeyError):
    """A registration method name is not registered; the message lists the valid names."""

    def __str__(self) -> str:  # KeyError would otherwise repr() the message
        return str(self.args[0]) if self.args else ""


class MissingDependencyError(RegistrationError, ImportError):
    """An optional back-end package (e.g. ``small_gicp``) is not installed."""
