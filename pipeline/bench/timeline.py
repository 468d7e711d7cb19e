"""A Dask scheduler preload that writes every finished task's compute interval to a file.

``dask scheduler --preload pipeline.bench.timeline`` with ``TEMPENS_TIMELINE=<file>`` set:
each task that finishes (or fails) appends one JSON line ``{key, worker, pid, start, stop,
state}`` (epoch seconds, as the worker measured them), and each task assigned to a worker
``{key, state: "processing", at}``. Lines are flushed as they are written,
so a scheduler that is SIGKILLed leaves every line it had written. ``bench-soak`` reads them;
a user can preload it on any scheduler to see where a long stage's time went.
"""

from __future__ import annotations

import json
import os
import time
from typing import Any

from distributed.diagnostics.plugin import SchedulerPlugin

#: The environment variable naming the file the scheduler appends to.
TIMELINE_ENV = "TEMPENS_TIMELINE"


class TaskTimeline(SchedulerPlugin):
    """Appends one line per finished task's compute interval to ``path``."""

    name = "tempens-timeline"

    def __init__(self, path: str) -> None:
        self.path = path
        self.scheduler = None

    async def start(self, scheduler) -> None:
        self.scheduler = scheduler

    def transition(self, key, start: str, finish: str, *args: Any, stimulus_id: str = "",
                   **kwargs: Any) -> None:
        if finish == "processing":  # assigned to a worker: in flight until it finishes
            self._write({"key": str(key), "state": "processing", "at": time.time()})
            return
        if start != "processing" or finish not in ("memory", "erred"):
            return
        worker = kwargs.get("worker")
        state = self.scheduler.workers.get(worker) if self.scheduler and worker else None
        for interval in kwargs.get("startstops", ()):
            if interval["action"] != "compute":
                continue
            self._write({"key": str(key), "worker": worker,
                         "pid": state.pid if state else None, "start": interval["start"],
                         "stop": interval["stop"], "state": finish})

    def _write(self, line: dict) -> None:
        with open(self.path, "a", buffering=1) as sink:
            sink.write(json.dumps(line) + "\n")


def dask_setup(scheduler) -> None:
    """The preload hook: registers the plugin on ``$TEMPENS_TIMELINE``."""
    scheduler.add_plugin(TaskTimeline(os.environ[TIMELINE_ENV]))


def read_timeline(path: os.PathLike) -> list[dict]:
    """The lines a scheduler wrote, in order; a line cut by a kill is left out."""
    if not os.path.exists(path):
        return []
    lines = []
    with open(path) as source:
        for text in source:
            try:
                lines.append(json.loads(text))
            except json.JSONDecodeError:
                continue
    return lines
