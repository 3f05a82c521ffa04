"""Typed exceptions of the control core."""

from __future__ import annotations


class ControlInputError(ValueError):
    """An argument of the control core has the wrong shape, type or value."""
