"""The exception and warning family of piezo-ident.

Every exception also subclasses a builtin, so callers can catch either
``piezo_ident.errors.InputError`` or plain ``ValueError``.  The CLI turns
every :class:`PiezoIdentError` into one sentence on stderr and exit code 2.
"""

from __future__ import annotations


class PiezoIdentError(Exception):
    """Base class of every error raised on purpose by piezo-ident."""


class InputError(PiezoIdentError, ValueError):
    """A recording, file or argument that cannot be used as given."""


class ModelError(PiezoIdentError, ValueError):
    """A model or controller that is missing a part or cannot be used (e.g. not invertible)."""


class FitError(PiezoIdentError, RuntimeError):
    """An identification that could not be carried out (solver failure, data not informative)."""


class NotFittedError(PiezoIdentError, AttributeError):
    """A fitter used before ``fit`` was called."""


class PiezoIdentWarning(UserWarning):
    """A result that is usable but deserves the user's attention."""
