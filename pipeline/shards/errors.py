"""The one error type of shard preprocessing."""

from __future__ import annotations

from pathlib import Path

from model.errors import InputError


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
