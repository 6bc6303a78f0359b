"""The single error hierarchy of labrl.

Every error the command line reports without a traceback derives from
:class:`Error`. Its ``exit_code`` is what ``labrl`` exits with (docs/design.md:
1 runtime failure, 2 bad input).
"""

from __future__ import annotations


class Error(Exception):
    """Base of every labrl error; ``exit_code`` is the CLI's exit status."""

    exit_code = 1


class InputError(Error):
    """Bad input from the user: a recipe, an argument, a path (exit 2)."""

    exit_code = 2


class RecipeError(InputError):
    """A recipe that does not validate.

    Args:
        source: the file (or ``--set``) the value came from.
        key: dotted path of the offending key, e.g. ``reservoir.input_bias``.
        message: what was expected.
    """

    def __init__(self, source: str, key: str, message: str):
        self.source, self.key, self.message = source, key, message
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {message}")


class SafetyError(InputError):
    """A setting that would exceed a hardware safety limit; nothing was sent."""


class BackendUnavailable(InputError):
    """A backend (or command) named in a recipe that is not installed or fails to load."""


class InstrumentError(Error):
    """An instrument fault: lost connection, timeout, an SCPI error (exit 1)."""


class DivergenceError(Error):
    """The readout weights became NaN or infinite (exit 1)."""


class StorageError(Error):
    """A run-directory file that could not be written: a full disk, a lost mount (exit 1)."""


class LockedError(Error):
    """A run directory or instrument owned by another process; nothing was done (exit 1)."""
