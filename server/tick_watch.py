"""Noticing that the tick falls behind, and which stage of the tick took the time.

The tick loop calls :meth:`TickWatch.record` once per tick with the seconds each stage took
(``perf_counter`` differences: drain and the pipeline's stages). The watch counts ticks in
one-second buckets; a bucket whose rate is below ``share`` of the target is *slow*. When
slow buckets have followed each other for ``hold`` seconds, :meth:`record` returns one
:class:`FallingBehind` naming the stage that used the most time over that stretch; it
returns another only after ``repeat`` seconds, so a server that stays overloaded logs one
line every ``repeat`` seconds, not one per tick. Wall time that no stage accounts for (the
event loop serving other work, or the process waiting for a CPU) counts as ``other``.

Sans-I/O: time comes in as arguments, so the detector is tested without a clock.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from dve.server.pipeline import STAGES as PIPELINE_STAGES

#: The stages of one tick, in order (server/tick.py: the drain, then the pipeline's).
STAGES = ("drain", *PIPELINE_STAGES)
BUCKET_S = 1.0
SHARE = 0.9
HOLD_S = 5.0
REPEAT_S = 30.0


@dataclass(frozen=True)
class FallingBehind:
    """The tick rate stayed below ``share`` of the target for ``seconds``."""

    rate: float  # ticks per second over the slow stretch
    target: float
    seconds: float
    stage: str  # the stage (or "other") that took the most time
    stage_ms_per_tick: float
    stages_ms_per_tick: dict[str, float]

    def fields(self) -> dict[str, object]:
        """Log fields: the rate against the target, the slowest stage, every stage."""
        return {"tick_rate": round(self.rate, 1), "target_hz": self.target,
                "seconds": round(self.seconds, 1), "stage": self.stage,
                "stage_ms_per_tick": round(self.stage_ms_per_tick, 2),
                **{f"{name}_ms": round(ms, 2) for name, ms in self.stages_ms_per_tick.items()}}


class TickWatch:
    """Detects a tick rate below ``share`` x ``target_hz`` for ``hold`` seconds."""

    def __init__(self, target_hz: float, share: float = SHARE, hold: float = HOLD_S,
                 repeat: float = REPEAT_S, bucket: float = BUCKET_S) -> None:
        self.target = target_hz
        self.share, self.hold, self.repeat, self.bucket = share, hold, repeat, bucket
        self._bucket_start: float | None = None
        self._bucket_ticks = 0
        self._bucket_stages: Counter[str] = Counter()
        self._slow_since: float | None = None
        self._slow_ticks = 0
        self._slow_stages: Counter[str] = Counter()
        self._last_warning: float | None = None

    def record(self, now: float, stages: dict[str, float]) -> FallingBehind | None:
        """One tick that ended at ``now`` (seconds) and its stages' seconds; a
        :class:`FallingBehind` when the rate has been too low for ``hold`` seconds."""
        if self._bucket_start is None:
            self._bucket_start = now
        self._bucket_ticks += 1
        self._bucket_stages.update(stages)
        elapsed = now - self._bucket_start
        if elapsed < self.bucket:
            return None
        slow = self._bucket_ticks / elapsed < self.share * self.target
        if slow:
            if self._slow_since is None:
                self._slow_since = self._bucket_start
            self._slow_ticks += self._bucket_ticks
            self._slow_stages.update(self._bucket_stages)
            self._slow_stages["other"] += max(0.0, elapsed - sum(self._bucket_stages.values()))
        else:
            self._slow_since, self._slow_ticks = None, 0
            self._slow_stages = Counter()
        self._bucket_start, self._bucket_ticks = now, 0
        self._bucket_stages = Counter()
        return self._verdict(now, now - self._slow_since) if self._slow_since is not None else None

    def _verdict(self, now: float, seconds: float) -> FallingBehind | None:
        if seconds < self.hold or (self._last_warning is not None
                                   and now - self._last_warning < self.repeat):
            return None
        self._last_warning = now
        names = dict.fromkeys((*STAGES, *self._slow_stages, "other"))  # recorded ones too
        per_tick = {name: 1e3 * self._slow_stages[name] / self._slow_ticks for name in names}
        stage = max(per_tick, key=per_tick.__getitem__)
        return FallingBehind(self._slow_ticks / seconds, self.target, seconds, stage,
                             per_tick[stage], per_tick)
