"""The two streaming variants of the paper, defined once.

Every other module reads T, F, M, N and the evaluation interval from here.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

from av2.datasets.motion_forecasting.constants import (
    AV2_SCENARIO_OBS_TIMESTEPS,
    AV2_SCENARIO_TOTAL_TIMESTEPS,
)

from model.errors import InputError

#: Steps in one AV2 scenario (11 s at 10 Hz) and the benchmark's observed prefix.
TOTAL_STEPS: int = AV2_SCENARIO_TOTAL_TIMESTEPS
BENCHMARK_OBSERVED: int = AV2_SCENARIO_OBS_TIMESTEPS


@dataclass(frozen=True)
class Variant:
    """A streaming formulation: M frames, each observing T steps and predicting F.

    Frame ``c`` (current step) observes steps ``c-T+1 .. c`` and predicts ``c+1 .. c+F``.
    The M frames have current steps ``T .. T+M-1``; the latest frame is ``T+M-1`` and every
    frame's prediction is sliced to the evaluation interval ``[T+M, TOTAL_STEPS)``.

    A lagged variant (``lagged(k)``, named ``<name>-lag<k>``) has the same frames ``k`` steps
    earlier: TempEns's prediction ``k`` frames back, which the consistency diagnostic compares
    with the latest one. It uses its family's shard windows (AV2's focal track is observed
    over the whole scenario).
    """

    name: str
    num_historical_steps: int  # T
    num_future_steps: int  # F
    num_recurrent_steps: int  # R: must divide F so that each proposal step emits whole steps
    needs_future: bool  # whether the variant reads steps the test split does not have
    num_frames: int = 10  # M
    num_modes: int = 6  # N
    lag: int = 0  # steps the frames end before the family's latest frame

    @property
    def family(self) -> str:
        """The unlagged variant's name (the shards' windows are listed under it)."""
        return self.name.removesuffix(f"-lag{self.lag}")

    def lagged(self, lag: int) -> Variant:
        """This variant's frames ``lag`` steps earlier (``lag`` 0: the variant itself)."""
        family = VARIANTS[self.family]
        if lag == 0:
            return family
        if not 0 < lag < family.num_historical_steps:
            raise InputError(f"a lag must be in 0..{family.num_historical_steps - 1}, got {lag}")
        return dataclasses.replace(family, name=f"{family.name}-lag{lag}", lag=lag)

    @property
    def frame_steps(self) -> tuple[int, ...]:
        """Current steps of the M frames, oldest first."""
        first = self.num_historical_steps - self.lag
        return tuple(range(first, first + self.num_frames))

    @property
    def latest_step(self) -> int:
        return self.frame_steps[-1]

    @property
    def eval_start(self) -> int:
        """First evaluated scenario step."""
        return self.latest_step + 1

    @property
    def eval_steps(self) -> int:
        """H: the number of evaluated steps."""
        return TOTAL_STEPS - self.eval_start

    @property
    def eval_interval(self) -> tuple[int, int]:
        """Evaluated steps as [start, end) offsets into the benchmark's future (step 50 = 0)."""
        return self.eval_start - BENCHMARK_OBSERVED, TOTAL_STEPS - BENCHMARK_OBSERVED

    def window(self, current_step: int) -> tuple[int, int]:
        """Scenario steps [start, end) of the window whose current step is ``current_step``.

        ``end`` may exceed TOTAL_STEPS: those future steps do not exist and are invalid.
        """
        start = current_step - self.num_historical_steps + 1
        return start, current_step + self.num_future_steps + 1

    def horizon_slice(self, current_step: int) -> slice:
        """Indices into a frame's F predicted steps that fall in the evaluation interval."""
        first = self.eval_start - (current_step + 1)
        return slice(first, first + self.eval_steps)


# 3 recurrent steps split the 60 future steps into chunks of 20 (the reference AV2 setting).
V50_60 = Variant("50_60", num_historical_steps=50, num_future_steps=60, num_recurrent_steps=3,
                 needs_future=True)
# 3 does not divide 70; 5 gives chunks of 14 steps, the divisor closest to the reference's 20.
V40_70 = Variant("40_70", num_historical_steps=40, num_future_steps=70, num_recurrent_steps=5,
                 needs_future=False)

VARIANTS: dict[str, Variant] = {v.name: v for v in (V50_60, V40_70)}


def get_variant(name: str) -> Variant:
    """Look a variant up by name (``50_60`` or ``40_70``, a ``V`` prefix is accepted; a
    ``-lag<k>`` suffix gives ``lagged(k)``)."""
    key, lag = name.upper().removeprefix("V"), 0
    if found := re.fullmatch(r"(.+)-LAG(\d+)", key):
        key, lag = found.group(1), int(found.group(2))
    if key not in VARIANTS:
        raise InputError(f"unknown variant {name!r}; choose one of {sorted(VARIANTS)}")
    return VARIANTS[key].lagged(lag)
