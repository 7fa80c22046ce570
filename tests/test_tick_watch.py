"""The falling-behind detector (server/tick_watch.py), driven with made-up clocks."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from dve.server.tick_watch import STAGES, TickWatch

TARGET = 60.0


def _ticks(watch: TickWatch, rate: float, seconds: float, start: float = 0.0,
           stages: dict[str, float] | None = None) -> list:
    """Feed ``rate`` ticks a second for ``seconds``; the warnings it returned."""
    stages = stages or dict.fromkeys(STAGES, 0.1 / rate)
    found = []
    for i in range(1, int(rate * seconds) + 1):
        behind = watch.record(start + i / rate, stages)
        if behind is not None:
            found.append((start + i / rate, behind))
    return found


def test_a_slow_tick_rate_warns_after_five_seconds_and_names_the_stage():
    watch = TickWatch(TARGET)
    stages = {"drain": 0.001, "advance": 0.030, "publish": 0.004, "send": 0.001}
    found = _ticks(watch, 20.0, 12.0, stages=stages)
    assert len(found) == 1
    when, behind = found[0]
    assert 5.0 <= when <= 6.5
    assert behind.stage == "advance"
    assert behind.rate < 0.9 * TARGET and behind.target == TARGET
    assert abs(behind.stage_ms_per_tick - 30.0) < 1e-6
    fields = behind.fields()
    assert fields["stage"] == "advance" and fields["advance_ms"] == 30.0


def test_the_warning_repeats_only_after_the_repeat_interval():
    watch = TickWatch(TARGET, repeat=30.0)
    found = _ticks(watch, 30.0, 70.0)
    assert [round(t) for t, _ in found] in ([5, 35, 65], [6, 36, 66])


def test_time_outside_every_stage_is_named_other():
    watch = TickWatch(TARGET)
    found = _ticks(watch, 10.0, 8.0, stages=dict.fromkeys(STAGES, 0.0001))
    assert found and found[0][1].stage == "other"


def test_a_short_dip_or_a_recovery_resets_the_stretch():
    watch = TickWatch(TARGET)
    assert not _ticks(watch, 20.0, 4.0)
    assert not _ticks(watch, 60.0, 2.0, start=4.0)
    assert not _ticks(watch, 20.0, 4.0, start=6.0)  # 4 s slow again: still not 5 s in a row


@settings(max_examples=50, deadline=None)
@given(rate=st.floats(0.9 * TARGET + 0.5, 2 * TARGET), seconds=st.floats(6.0, 40.0))
def test_a_rate_at_or_above_ninety_percent_never_warns(rate, seconds):
    assert not _ticks(TickWatch(TARGET), rate, seconds)


@settings(max_examples=50, deadline=None)
@given(rate=st.floats(2.0, 0.9 * TARGET - 1.0), seconds=st.floats(7.0, 29.0))
def test_a_rate_below_ninety_percent_for_longer_than_the_hold_warns_once(rate, seconds):
    assert len(_ticks(TickWatch(TARGET), rate, seconds)) == 1
