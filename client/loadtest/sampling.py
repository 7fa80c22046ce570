"""How often a load test samples what its figures rest on.

A p99 needs many samples: of a hundred it is set by the two slowest. The bots' own
behaviour changes an avatar's wish only every few seconds, and a probe that compared its
view with a snapshot every 2 s gave a handful of dead-reckoning samples, so a default run
(20 clients, 10 s) measured latency from about 65 intents and the DR error from 7
snapshots. :func:`plan_sampling` picks, from the run's size, the rate of measured intents
per bot and the probes' snapshot interval that reach :data:`LATENCY_SAMPLES_WANTED` and
:data:`DR_SAMPLES_WANTED` (with a margin), within bounds that keep the measurement's own
load small: the behaviour's own turns count, so a run of 600 wandering clients or more
paces none.

:class:`IntentPacer` makes the extra intents: every ``1/hz`` s the bot walks at another
pace (full speed down to 3.5 % slower), a new wish the server answers with an Entity
State at once (it publishes an avatar whose velocity changed right after the next step),
hardly a change in where it walks. Consecutive wishes are at least one frame and half a
period apart (50 ms at 10 Hz), so one seldom reaches the server in the same tick as the
next, where the next would overtake it.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np

from dve.client.console.bots import Wander

LATENCY_SAMPLES_WANTED = 1000
DR_SAMPLES_WANTED = 100
#: Plan for this many times the wanted samples: joins, the window's edges and a load
#: generator that wakes late on a busy machine (its frames then come in bursts, a bot's
#: at one instant, and a probe's snapshot is late) each cost some.
SAMPLING_MARGIN = 2.0
#: The probes' snapshot interval stays within these bounds (s) ...
DR_INTERVAL_MIN_S = 0.05
DR_INTERVAL_MAX_S = 2.0
#: ... and fetches at most this many entity rows per second (a 10,000-entity world: one
#: snapshot every 0.5 s), so the server being measured is not busy serving its probe.
DR_ROWS_PER_S = 20_000
#: New wishes a second a behaviour makes by itself (wander: a new heading every 3 s on
#: average; the others are not counted on), so a run of many clients adds none.
NATURAL_INTENT_HZ = {"wander": 1.0 / Wander.turn_every}
#: At most this share of a worker's time goes to its probe's DR samples (a sample that
#: took 150 ms, on a busy machine, waits as long before the next, whatever the interval
#: asked for): the samples never come back to back.
DR_TIME_SHARE = 0.5
#: The paces a bot cycles through, one per measured intent (factors of the behaviour's
#: speed): steps of 0.5 % of walking speed are ~0.007 m/s, seven times the matcher's
#: velocity tolerance; eight different ones, so a state that arrives late (its intent
#: overtaken) cannot pass for the answer to the next intent, as it could with two.
PACE_FACTORS = tuple(1.0 - 0.005 * k for k in range(8))


@dataclass(frozen=True)
class Sampling:
    """``intent_hz``: measured intents per bot per second on top of the behaviour's own
    turns; ``dr_interval_s``: seconds between a probe's snapshot comparisons."""

    intent_hz: float
    dr_interval_s: float


def plan_sampling(clients: int, duration_s: float, ramp_s: float, processes: int,
                  frame_hz: float, entities: int, behaviour: str = "wander") -> Sampling:
    """Rates that give a run of this size enough latency samples (intents answered in the
    measured window, ``duration_s`` long, beyond those of the behaviour's own turns) and
    DR samples (one probe per worker process, sampling from its join through the ramp and
    the window)."""
    bot_seconds = clients * duration_s
    own = bot_seconds * NATURAL_INTENT_HZ.get(behaviour, 0.0)
    wanted_intents = max(0.0, LATENCY_SAMPLES_WANTED * SAMPLING_MARGIN - own) / bot_seconds
    probes = min(processes, clients)
    interval = (ramp_s + duration_s) * probes / (DR_SAMPLES_WANTED * SAMPLING_MARGIN)
    floor = max(DR_INTERVAL_MIN_S, entities / DR_ROWS_PER_S)
    return Sampling(intent_hz=min(frame_hz, wanted_intents),
                    dr_interval_s=min(max(interval, floor), DR_INTERVAL_MAX_S))


class IntentPacer:
    """Turns a behaviour's velocity into a new wish every ``1/hz`` s (0: never) by
    stepping through :data:`PACE_FACTORS`; the first change comes at a random phase, so
    many bots' intents spread over time."""

    def __init__(self, hz: float, rng: random.Random, now: float) -> None:
        self.period = 1.0 / hz if hz > 0 else math.inf
        self.next_at = now + rng.random() * self.period if hz > 0 else math.inf
        self.step = 0

    def pace(self, now: float, velocity: np.ndarray) -> np.ndarray:
        if now >= self.next_at:
            self.step = (self.step + 1) % len(PACE_FACTORS)
            # keep the rate, but never two wishes closer than half a period (frames that
            # come in a burst after a stall would otherwise each bring one)
            self.next_at = max(self.next_at + self.period, now + self.period / 2)
        return velocity * PACE_FACTORS[self.step]
