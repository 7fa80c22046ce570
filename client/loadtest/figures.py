"""What each load-test figure is, for a person: a label, a unit and one line of meaning
per summary key (the keys stay the names ``--require`` takes), and numbers written out
in full (``8,433 B/s``, ``0.001226 m``), never as ``8.433e+03``.

The report (:mod:`.loadtest_markdown`) and the terminal summary both print through here,
so the two always say the same thing; both warn where a figure rests on too few samples.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from dve.client.loadtest.sampling import DR_SAMPLES_WANTED, LATENCY_SAMPLES_WANTED

#: Significant digits a figure is shown with (a count is shown whole).
DIGITS = 4
#: Below this a figure is shown as 0: nothing the load test measures is that fine.
SMALLEST = 1e-9


@dataclass(frozen=True)
class Figure:
    """``unit`` "" is a count."""

    label: str
    unit: str
    meaning: str


_F = Figure
FIGURES: dict[str, Figure] = {
    "tick_hz": _F("tick rate asked for", "Hz", "the spawned server's tick rate; the tick "
                  "budget is 1/rate"),
    "entities": _F("entities", "", "entities in the generated world (ground plane and props)"),
    "knee_clients": _F("knee", "", "the most clients a step held, below every step that "
                       "did not"),
    "tick_p50_ms": _F("tick time p50", "ms", "median wall-clock time of one server tick "
                      "over the measured window"),
    "tick_p99_ms": _F("tick time p99", "ms", "99th percentile tick time; within the budget "
                      "the server keeps its rate"),
    "tick_max_ms": _F("tick time max", "ms", "upper bound of the slowest tick's histogram "
                      "bucket"),
    "status_tick_p99_ms": _F("tick time p99 (server's own)", "ms", "the server's p99 over "
                             "its last 600 ticks, start-up included (a cross-check)"),
    "tick_rate": _F("tick rate", "Hz", "simulation steps per wall-clock second, catch-up "
                    "steps included"),
    "tick_rate_error_pct": _F("tick rate error", "%", "how far the tick rate is from the "
                              "one asked for"),
    "publish_rate": _F("publishing ticks", "Hz", "ticks per second that sent state"),
    "overruns": _F("tick overruns", "", "ticks that took longer than the budget"),
    "overrun_pct": _F("tick overrun share", "%", "share of the window's ticks that overran"),
    "server_pdus_out_per_s": _F("server PDUs out", "PDUs/s", "PDUs the server sent per "
                                "second (mean)"),
    "server_bytes_out_per_s": _F("server bytes out", "B/s", "bytes the server sent per "
                                 "second (mean)"),
    "server_pdus_in_per_s": _F("server PDUs in", "PDUs/s", "PDUs the server received per "
                               "second (mean)"),
    "server_rejects": _F("server rejects", "", "datagrams the server refused in the window"),
    "lag_dropped_s": _F("simulated time dropped", "s", "simulated time the server gave up "
                        "catching up on when too far behind"),
    "server_cpu_pct": _F("server CPU", "%", "CPU of the server process (100 % = one core)"),
    "server_cpu_ms_per_tick": _F("server CPU per tick", "ms", "CPU time per simulated "
                                 "tick, blind to waiting for a core"),
    "server_rss_mb": _F("server memory", "MiB", "peak resident memory of the server"),
    "clients_requested": _F("clients asked for", "", "bot clients the run started"),
    "clients_joined": _F("clients joined", "", "bots that joined (Welcome, snapshot, "
                         "memberships)"),
    "join_failures": _F("join failures", "", "bots that never joined"),
    "join_p50_s": _F("join time p50", "s", "Join sent -> snapshot applied and memberships "
                     "made (median)"),
    "join_p99_s": _F("join time p99", "s", "99th percentile join time"),
    "join_max_s": _F("join time max", "s", "the slowest join"),
    "latency_p50_ms": _F("latency p50", "ms", "intent sent -> the Entity State it caused "
                         "back at the bot's socket (median)"),
    "latency_p99_ms": _F("latency p99", "ms", "99th percentile of that latency"),
    "latency_samples": _F("latency samples", "", "intents answered in the measured window"),
    "intents_unanswered": _F("intents unanswered", "", "intents no state answered within "
                             "5 s"),
    "client_backlog_p50_ms": _F("bot queue wait p50", "ms", "how long answering states "
                                "waited in the bot process (the load generator's share)"),
    "client_backlog_p99_ms": _F("bot queue wait p99", "ms", "99th percentile of that wait"),
    "loss_pct": _F("loss", "%", "datagrams the bots' sockets dropped plus event gaps, of "
                   "all datagrams"),
    "loss_pct_client_max": _F("loss, worst bot", "%", "the loss of the bot that lost most"),
    "event_gaps": _F("event gaps", "", "events missed on multicast before recovery"),
    "socket_drops": _F("socket drops", "", "datagrams the bots' sockets and queues dropped"),
    "down_bytes_per_s_per_client": _F("downlink per bot", "B/s", "bytes received per bot "
                                      "per second joined (mean)"),
    "down_bytes_per_s_client_max": _F("downlink, busiest bot", "B/s", "the bot that "
                                      "received most"),
    "up_bytes_per_s_per_client": _F("uplink per bot", "B/s", "bytes sent per bot per "
                                    "second joined (mean)"),
    "up_bytes_per_s_client_max": _F("uplink, busiest bot", "B/s", "the bot that sent most"),
    "force_feedback": _F("force feedback PDUs", "", "ForceFeedback PDUs the haptic bots "
                         "received"),
    "dr_error_mean_m": _F("DR error mean", "m", "distance between what the probe shows "
                          "and the server's truth (mean of the samples' means)"),
    "dr_error_p95_m": _F("DR error p95", "m", "the worst sample's 95th percentile of that "
                         "distance"),
    "dr_error_max_m": _F("DR error max", "m", "the largest distance seen"),
    "dr_avatar_error_p95_m": _F("DR error p95, avatars", "m", "the same for avatars only "
                                "(they turn; props do not)"),
    "dr_samples": _F("DR samples", "", "snapshots the probes compared with their view"),
    "workers_cpu_pct": _F("load generator CPU", "%", "CPU of the worker processes (100 % "
                          "= one core)"),
    "workers_rss_mb": _F("load generator memory", "MiB", "peak resident memory of the "
                         "workers"),
}


def figure(name: str) -> Figure:
    """The figure behind a summary key (an unknown key: its own name, no unit)."""
    return FIGURES.get(name, Figure(name, "", ""))


def number(value: float, count: bool = False) -> str:
    """``value`` in fixed notation: whole with thousands separators when it is a count or
    has more than :data:`DIGITS` digits, else :data:`DIGITS` significant digits with
    trailing zeros dropped."""
    if abs(value) < SMALLEST:
        return "0"
    rounded = float(f"{value:.{DIGITS}g}")  # 999.96 -> 1000: then it is shown whole
    if count or abs(rounded) >= 10 ** (DIGITS - 1):
        return f"{round(value):,}"
    decimals = DIGITS - 1 - math.floor(math.log10(abs(rounded)))
    text = f"{rounded:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def show(name: str, value: Any) -> str:
    """A summary value with its unit, e.g. ``11.84 ms``; ``n/a`` when not measured."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return "n/a" if value is None or isinstance(value, int | float) else str(value)
    unit = figure(name).unit
    text = number(float(value), count=not unit)
    return f"{text} {unit}" if unit else text


#: (count figure, samples wanted, the figures that rest on it)
_SAMPLE_BASES = (("latency_samples", LATENCY_SAMPLES_WANTED, "latency p50 and p99"),
                 ("dr_samples", DR_SAMPLES_WANTED, "the DR error figures"))


def sample_warnings(summary: Mapping[str, Any]) -> list[str]:
    """One sentence per figure that rests on fewer samples than it needs (a p99 of a
    hundred samples is the second-slowest of them: it says little)."""
    warnings = []
    for key, wanted, what in _SAMPLE_BASES:
        if key not in summary:
            continue
        count = summary[key] if isinstance(summary[key], int | float) else 0
        if count < wanted:
            warnings.append(f"{what} rest on {number(count, count=True)} samples, fewer than "
                            f"the {wanted:,} they need: treat them as rough, or run longer "
                            f"(--duration)")
    return warnings
