"""report.md and the terminal summary of a load test, for a person.

report.md opens with the run's parameters, then the targets (every missed one marked
**MISSED**), warnings where a figure rests on too few samples, every figure with its unit
and meaning (and the name ``--require`` takes), the plots, and the knee when one was
searched. The terminal summary is the same figures, one a line, with the same markers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from dve.client.loadtest.figures import figure, number, sample_warnings, show

MISSED = "MISSED"
_OPS = {"<=": "≤", ">=": "≥", "<": "<", ">": ">", "==": "="}
_PLOT_ALT = {"tick.png": "server tick time over the run",
             "latency.png": "intent latency over the run",
             "bandwidth.png": "bytes per second per bot over the run",
             "ramp.png": "tick and latency p99 against the number of clients"}


def describe_run(config: Mapping[str, Any]) -> str:
    """One line of the run's size, for the report's title and the plots'."""
    parts = [f"{number(config.get('clients', 0), count=True)} clients",
             f"{number(config.get('entities', 0), count=True)} entities",
             f"{config.get('tick_hz', 0):g} Hz"]
    if "duration" in config:
        parts.append(f"{config.get('ramp', 0):g} s ramp + {config['duration']:g} s measured")
    if config.get("behaviour"):
        parts.append(str(config["behaviour"]))
    return ", ".join(parts)


def _plural(count: int, word: str) -> str:
    return f"{count:,} {word}{'' if count == 1 else 'es' if word.endswith('s') else 's'}"


def parameter_rows(config: Mapping[str, Any], faults: Mapping[str, Any]
                   ) -> list[tuple[str, str]]:
    """(parameter, value) of the run, as asked for."""
    c = config
    bots = _plural(int(c.get("clients", 0)), "bot")
    if "processes" in c:
        bots += f" over {_plural(min(int(c['processes']), int(c['clients'])), 'worker process')}"
    roles = [f"{c[k]} {what}" for k, what in (("trackers", "tracking hands"),
                                              ("haptics", "holding a haptic tool"))
             if c.get(k)]
    rows = [("clients", bots + (f" ({', '.join(roles)})" if roles else ""))]
    world = f"{number(c.get('entities', 0), count=True)} entities"
    if c.get("prop_kind"):
        world += f" ({c['prop_kind']} props)"
    rows.append(("server", f"spawned, {world}" if not c.get("server") else str(c["server"])))
    rows.append(("tick rate", f"{c.get('tick_hz', 0):g} Hz"))
    if "duration" in c:
        rows.append(("time", f"{c.get('ramp', 0):g} s ramp (joins spread evenly), then "
                             f"{c['duration']:g} s measured"))
    if c.get("behaviour"):
        rows.append(("bots", f"{c['behaviour']}, {c.get('frame_hz', 0):g} frames/s"))
    method = faults.get("method", "none")
    if faults.get("loss_pct") or faults.get("delay_ms"):
        rows.append(("faults", f"loss {faults.get('loss_pct', 0):g} %, delay "
                               f"{faults.get('delay_ms', 0):g} ms, through {method}"))
    else:
        rows.append(("faults", "none"))
    sampling = c.get("sampling")
    if sampling:
        rows.append(("sampling", f"{number(sampling['intent_hz'])} extra intents per bot "
                                 f"per second; DR error every "
                                 f"{number(sampling['dr_interval_s'])} s per probe"))
    for key, name in (("server_args", "server arguments"), ("requirements", "--require")):
        if c.get(key):
            rows.append((name, " ".join(f"`{a}`" for a in c[key])))
    if "seed" in c:
        rows.append(("seed", str(c["seed"])))
    return rows


def _target_text(target: Mapping[str, Any]) -> str:
    return f"{_OPS.get(target['op'], target['op'])} {show(target['name'], target['value'])}"


def missed_targets(report: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    return [t for t in report.get("targets", ()) if not t["ok"]]


def _table(head: Sequence[str], rows: Sequence[Sequence[str]], align: str) -> list[str]:
    return (["| " + " | ".join(head) + " |", "|" + "|".join(align) + "|"]
            + ["| " + " | ".join(r) + " |" for r in rows])


def markdown(report: Mapping[str, Any]) -> str:
    """report.md: parameters, targets, warnings, figures, plots, knee."""
    summary, config = report["summary"], report["config"]
    lines = [f"# dve load test: {describe_run(config)}", "", "## Parameters", ""]
    lines += _table(("parameter", "value"), parameter_rows(config, report["faults"]),
                    ("---", "---"))
    lines += ["", "## Targets", ""]
    lines += _table(("figure", "measured", "target", "result"), [
        (figure(t["name"]).label, show(t["name"], summary.get(t["name"])), _target_text(t),
         "met" if t["ok"] else f"**{MISSED}**") for t in report.get("targets", ())],
        ("---", "---:", "---:", ":--:"))
    warnings = sample_warnings(summary)
    if warnings:
        lines += ["", "## Warnings", ""] + [f"- **Too few samples:** {w}." for w in warnings]
    lines += ["", "## Figures", ""]
    lines += _table(("figure", "value", "meaning", "name"), [
        (figure(name).label, show(name, value), figure(name).meaning, f"`{name}`")
        for name, value in summary.items()], ("---", "---:", "---", "---"))
    if report.get("plots"):
        lines += ["", "## Plots", ""]
        for name in report["plots"]:
            lines += [f"![{_PLOT_ALT.get(name, name)}]({name})", ""]
        lines.pop()
    if report.get("knee"):
        k = report["knee"]
        lines += ["", "## Knee", "", f"Knee: {k['clients']} clients held (steps: "
                  + ", ".join(f"{s['clients']}{'' if s['held'] else ' x'}" for s in k["steps"])
                  + ")."]
    return "\n".join(lines) + "\n"


def terminal_rows(report: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(figure, value) lines of the end-of-run summary: every figure with its unit, each
    missed target marked MISSED, then the targets' verdict and the warnings."""
    summary = report["summary"]
    missed = missed_targets(report)
    rows = []
    for name, value in summary.items():
        text = show(name, value)
        wanted = [_target_text(t) for t in missed if t["name"] == name]
        if wanted:
            text += f"   {MISSED} (target {', '.join(wanted)})"
        rows.append((figure(name).label, text))
    targets = report.get("targets", ())
    if missed:
        rows.append(("targets", f"{len(missed)} of {len(targets)} {MISSED}: "
                     + ", ".join(f"{figure(t['name']).label} {_target_text(t)}"
                                 for t in missed)))
    elif targets:
        rows.append(("targets", f"all {len(targets)} met"))
    rows += [("warning", f"too few samples: {w}") for w in sample_warnings(summary)]
    return rows
