"""One stage of a study: a ``tempens`` command given as its typed spec."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.cli import command_parser
from pipeline.options import spec_argv


@dataclass(frozen=True)
class Stage:
    """One ``tempens`` command of the study, given as its typed spec."""

    name: str
    command: str
    spec: Any  # the command's stage spec (SynthSpec, ShardSpec, TrainBaseSpec, ...)
    output: Path  # exists once the stage is done
    # One single-threaded process: consecutive such stages run side by side (--jobs).
    single_process: bool = False
    # A base training's committed state (``<keep>/checkpoints/last.ckpt`` and ``logs/``),
    # which a bare machine resumes from; ``--save-state`` refreshes it (repository-relative).
    keep: Path | None = None
    # The seed table reads this phase's base: --save-state commits its base.ckpt and
    # metrics.json once it is trained, for a bare machine has no other copy of the chosen
    # epoch's weights (only last.ckpt travels, and the best epoch's file stays behind).
    keep_base: bool = False
    # A study-v3 decoder: once trained, its agg.ckpt is kept under data/weights to commit.
    keep_decoder: bool = False
    # Its output is committed from an earlier sitting (a kept decoder, or the choice made
    # from kept decoders) and is used as it is: a bare machine does not redo it.
    committed: bool = False

    @property
    def argv(self) -> tuple[str, ...]:
        """The command line (its flags come from the command's own parser)."""
        return (self.command, *spec_argv(command_parser(self.command), self.spec))
