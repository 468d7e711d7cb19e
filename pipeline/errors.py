"""The one error type of reading a source file (AV2 scenarios, AV1 sequences and maps)."""

from __future__ import annotations

from pathlib import Path

from model.errors import InputError, StageError

#: The share of its scenarios a stage may lose (skipped as unreadable or unconvertible)
#: before its summary line says so; losing all of them fails the stage.
LOST_SHARE = 0.05


class ScenarioError(InputError):
    """A scenario that cannot be converted, with the offending file and why.

    The pipeline catches it per scenario, so one bad file is reported and skipped
    instead of failing a whole shard.
    """

    def __init__(self, path: Path | str, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self) -> tuple[type[ScenarioError], tuple[Path, str]]:
        # Dask ships errors between processes; the default would pass the message as `path`.
        return type(self), (self.path, self.reason)


def read_source(path: Path, what: str) -> bytes:
    """The bytes of one source file; a missing or unreadable one is a ``ScenarioError``
    saying so of ``what`` (e.g. "scenario parquet")."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(path, f"missing {what}") from None
    except OSError as err:
        raise ScenarioError(path, f"unreadable {what} ({err})") from err


def check_losses(lost: int, planned: int, example: str) -> str:
    """The summary line's note on the ``lost`` of ``planned`` scenarios a stage skipped: ""
    within ``LOST_SHARE``, else a note saying so. Raises ``StageError`` (exit 1) when every
    one was lost, ``example`` being one of them and why."""
    if planned and lost == planned:
        raise StageError(f"every one of its {planned} scenarios failed, e.g. {example}; "
                         "nothing usable was written")
    if planned and lost > LOST_SHARE * planned:
        return (f" (LOST {lost / planned:.0%} of its scenarios, more than the "
                f"{LOST_SHARE:.0%} a stage may lose)")
    return ""
