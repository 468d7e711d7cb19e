"""The project's own errors, by what the user can do about them.

``tempens`` (``pipeline.cli``) prints any of them as one line, ``tempens <command>: error:
<message>``, and exits with the class's ``exit_code``: 2 for inputs the user can fix (a
missing or mismatched checkpoint, cache or option), 1 for a stage that failed on valid
inputs. Everything else is a bug and keeps its traceback.

``InputError`` is also a ``ValueError`` and ``StageError`` a ``RuntimeError``, so callers
that caught the built-in types before this hierarchy existed still catch them.
"""

from __future__ import annotations


class TempensError(Exception):
    """Base of the errors ``tempens`` reports without a traceback."""

    exit_code = 1


class InputError(TempensError, ValueError):
    """Unusable inputs: files, options or values that do not fit the command."""

    exit_code = 2


class StageError(TempensError, RuntimeError):
    """A stage that failed on inputs it accepted (a task raised, a worker was lost)."""

    exit_code = 1
