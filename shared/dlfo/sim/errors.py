"""Typed exceptions raised by the simulated robot."""

from __future__ import annotations


class SimError(Exception):
    """Base class of every error raised by :mod:`dlfo.sim`."""


class InvalidCommandError(SimError, ValueError):
    """A wheel command is malformed: wrong shape, or not finite (NaN / inf)."""


class UnknownWorldError(SimError, ValueError):
    """A world name is not in the world registry."""


class InvalidPoseError(SimError, ValueError):
    """A requested robot pose is not finite or lies outside the world's free area."""


class SimDivergedError(SimError, RuntimeError):
    """The physics integration produced non-finite state or MuJoCo reset the data."""
