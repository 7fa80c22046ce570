"""dve loadtest: the CI run (20 clients, 500 entities, 5 s in a private namespace) has every
figure filled and plausible; --require gates the exit code; faults go through netem or the
relay; and the report arithmetic (histogram quantiles, loss, knee, requirements) on its own."""

from __future__ import annotations

import itertools
import json
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.cli import cli
from dve.client.loadtest.bot import BehaviourSpecError, make_behaviour
from dve.client.loadtest.faults import netem_argv, private_netns_name, rewrite_welcome
from dve.client.loadtest.figures import FIGURES, figure, show
from dve.client.loadtest.latency import IntentMatcher, world_velocity
from dve.client.loadtest.main import LoadTestOptions, plan_workers, sampling_of, summary_table
from dve.client.loadtest.markdown import markdown
from dve.client.loadtest.plots import client_count_varied
from dve.client.loadtest.report import (
    Requirement,
    RequirementError,
    client_figures,
    failed_requirements,
    held,
    highest_bucket,
    histogram_quantile,
    knee,
    known_figures,
    next_step,
    target_rows,
)
from dve.client.loadtest.sampling import DR_SAMPLES_WANTED, LATENCY_SAMPLES_WANTED, IntentPacer
from dve.client.loadtest.server import parse_metrics
from dve.client.loadtest.worker import socket_drops
from dve.client.loadtest.world import WorldSpecError, world_document
from dve.protocol.codec import decode_datagram
from dve.protocol.extension import GroupPlan, HeartbeatPdu, WelcomePdu
from dve.protocol.records import EntityId
from dve.sim.dead_reckoning.models import DRAlgorithm
from dve.sim.orientation import world_to_body_matrix

from netns import NetNamespace

PLOTS = ("tick.png", "latency.png", "bandwidth.png")  # ramp.png: when the clients varied


# ---------------------------------------------------------------------- end to end
@pytest.mark.netns
def test_ci_load_test_fills_every_figure(netns: NetNamespace, tmp_path: Path) -> None:
    out = tmp_path / "ci"
    result = CliRunner().invoke(cli, [
        "loadtest", "--clients", "20", "--entities", "500", "--duration", "5", "--ramp", "2",
        "--processes", "2", "--trackers", "2", "--haptics", "2", "--quiet", "--out", str(out),
        "--require", "clients_joined>=20"])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    s = report["summary"]
    filled = {k for k, v in s.items() if v is not None}
    assert set(s) - filled <= {"tick_max_ms"}, f"unfilled: {set(s) - filled}"
    assert set(s) <= known_figures()  # what --require may name is what reports hold
    assert s["clients_joined"] == 20 and s["join_failures"] == 0
    assert 0 < s["join_p50_s"] <= s["join_max_s"] < 20
    assert 0 < s["latency_p50_ms"] <= s["latency_p99_ms"] < 2000
    assert s["latency_samples"] >= 200  # paced intents: ~1,000 planned (was ~30)
    assert s["loss_pct"] <= 1.0
    assert s["tick_rate_error_pct"] <= 5.0
    assert 0 < s["tick_p50_ms"] <= s["tick_p99_ms"]
    assert s["down_bytes_per_s_per_client"] > s["up_bytes_per_s_per_client"] > 0
    assert s["server_cpu_pct"] > 0 and s["server_rss_mb"] > 0
    assert s["workers_cpu_pct"] > 0 and s["workers_rss_mb"] > 0
    assert s["dr_samples"] >= 20  # ~200 planned (was ~6)
    assert 0 <= s["dr_error_mean_m"] <= s["dr_error_max_m"] < 5
    assert s["entities"] == 500
    assert report["faults"]["method"] == "none"
    assert len(report["clients"]) == 20
    assert all(r["rx_datagrams"] > 0 for r in report["clients"])
    assert sum(r["tracker"] for r in report["clients"]) == 2
    assert set(PLOTS) <= set(report["plots"])
    assert ("ramp.png" in report["plots"]) == client_count_varied(report["series"])
    for name in report["plots"]:
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    table = (out / "report.md").read_text()
    assert "| tick time p99 | " in table and " ms | ≤ 33.3 ms | " in table
    assert "| latency p99 | " in table and "| `latency_p99_ms` |" in table
    assert all(f"]({name})" in table for name in report["plots"])
    # the server's and the workers' log lines are kept
    log = (out / "server.log").read_text()
    assert " started " in log and log.count("client_joined") == 20 and " stopped " in log
    for worker in (0, 1):
        lines = (out / "workers" / f"worker-{worker}.log").read_text()
        assert "worker_started" in lines and "worker_done" in lines and "joined=10" in lines


@pytest.mark.netns
def test_failed_requirement_exits_1_and_loss_goes_through_netem_or_relay(
        netns: NetNamespace, tmp_path: Path) -> None:
    out = tmp_path / "lossy"
    result = CliRunner().invoke(cli, [
        "loadtest", "--clients", "4", "--entities", "100", "--duration", "5", "--ramp", "0.5",
        "--loss", "5", "--quiet", "--out", str(out), "--require", "latency_p99_ms<=0.001"])
    assert result.exit_code == 1, result.output
    message = result.output.strip().splitlines()[-1]
    assert message.startswith("Error: requirement failed: latency_p99_ms = ")
    report = json.loads((out / "report.json").read_text())
    method = report["faults"]["method"]
    assert method == "netem" or method.startswith("relay")
    if method.startswith("relay"):  # this kernel: no sch_netem
        faults = report["faults"]
        assert faults["relay_dropped"] > 0
        assert 0.01 < faults["relay_dropped"] / (faults["relay_dropped"]
                                                 + faults["relay_passed"]) < 0.15
    assert report["summary"]["clients_joined"] == 4, [c.get("error") for c in report["clients"]]


def test_usage_errors_exit_2() -> None:
    runner = CliRunner()
    assert runner.invoke(cli, ["loadtest", "--require", "tick p99 < 3"]).exit_code == 2
    assert runner.invoke(cli, ["loadtest", "--clients", "0"]).exit_code == 2
    both = runner.invoke(cli, ["loadtest", "--server", "127.0.0.1:3001", "--spawn-server"])
    assert both.exit_code == 2
    assert runner.invoke(cli, ["loadtest", "--trackers", "30", "--clients", "3"]).exit_code == 2
    unknown = runner.invoke(cli, ["loadtest", "--require", "tick_p98_ms<=3"])
    assert unknown.exit_code == 2 and "no figure 'tick_p98_ms'" in unknown.output


# ---------------------------------------------------------------------- requirements
def test_requirement_parse_and_check() -> None:
    r = Requirement.parse("tick_p99_ms<=16.7")
    assert (r.name, r.op, r.value) == ("tick_p99_ms", "<=", 16.7)
    assert r.holds({"tick_p99_ms": 16.7}) and not r.holds({"tick_p99_ms": 16.8})
    assert not r.holds({"tick_p99_ms": None})  # a missing figure never passes
    assert Requirement.parse(" knee_clients >= 1e3 ").holds({"knee_clients": 1000.0})
    with pytest.raises(RequirementError, match="no figure 'nope'"):
        Requirement.parse("nope<1").holds({"tick_p99_ms": 1.0})
    for bad in ("tick_p99_ms", "tick_p99_ms=<3", "3<=x", "x<=abc"):
        with pytest.raises(RequirementError):
            Requirement.parse(bad)
    assert {"tick_p99_ms", "latency_p99_ms", "loss_pct", "server_cpu_ms_per_tick",
            "join_p99_s", "dr_error_p95_m", "workers_rss_mb", "knee_clients"} <= known_figures()
    failed = failed_requirements([r, Requirement.parse("loss_pct<=0.1")],
                                 {"tick_p99_ms": 20.0, "loss_pct": 0.0})
    assert failed == ["tick_p99_ms = 20.0, wanted <= 16.7"]


# ---------------------------------------------------------------------- statistics
def _cumulative(values: np.ndarray, bounds: list[float]) -> dict[float, float]:
    return {b: float((values <= b).sum()) for b in bounds}


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0005, 0.3), min_size=5, max_size=400), st.floats(0.05, 0.99))
def test_histogram_quantile_lies_in_the_bucket_of_the_true_quantile(samples, q) -> None:
    bounds = [0.001, 0.002, 0.004, 0.008, 0.012, 0.0167, 0.025, 0.033, 0.05, 0.1, 0.25, math.inf]
    values = np.array(samples)
    estimate = histogram_quantile(q, {}, _cumulative(values, bounds))
    ranked = np.sort(values)[max(0, math.ceil(q * len(values)) - 1)]  # the true order stat
    upper = next(b for b in bounds if ranked <= b)
    lower = max([0.0, *[b for b in bounds if b < upper]])
    assert lower - 1e-12 <= estimate <= min(upper, 0.25) + 1e-12


def test_histogram_window_is_the_difference_of_two_readings() -> None:
    bounds = [0.01, 0.033, 0.05, math.inf]
    start = _cumulative(np.full(100, 0.2), bounds)  # slow ticks before the window
    end = {b: start[b] + c for b, c in _cumulative(np.full(50, 0.005), bounds).items()}
    assert histogram_quantile(0.99, start, end) <= 0.01
    assert highest_bucket(start, end) == 0.01
    assert histogram_quantile(0.5, end, end) is None and highest_bucket(end, end) is None
    assert highest_bucket({}, _cumulative(np.array([0.001, 1.0]), bounds)) == math.inf


def test_parse_metrics_reads_the_tick_histogram() -> None:
    from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

    registry = CollectorRegistry()
    ticks = Histogram("dve_tick_seconds", "t", buckets=(0.01, 0.033), registry=registry)
    Counter("dve_tick_overruns", "o", registry=registry).inc(3)
    Counter("dve_rejects", "r", ["reason"], registry=registry).labels("bad").inc(2)
    for value in (0.005, 0.02, 0.5):
        ticks.observe(value)
    parsed = parse_metrics(generate_latest(registry).decode())
    assert parsed["tick_buckets"] == {0.01: 1.0, 0.033: 2.0, math.inf: 3.0}
    assert parsed["dve_tick_overruns_total"] == 3.0 and parsed["rejects"] == {"bad": 2.0}


def _record(**values) -> dict:
    base = {"joined": True, "join_s": 1.0, "latencies_ms": [10.0], "unanswered": 0,
            "socket_drops": 0, "queue_drops": 0, "event_gaps": 0, "rx_datagrams": 1000,
            "active_s": 10.0, "rx_bytes": 10_000, "tx_bytes": 1_000, "force_feedback": 0}
    return {**base, **values}


def test_client_figures_loss_bandwidth_and_failures() -> None:
    records = [_record(socket_drops=5, event_gaps=5, rx_datagrams=990), _record(),
               {"joined": False, "error": "ServerTimeout"}]
    figures = client_figures(records, [])
    assert figures["clients_joined"] == 2 and figures["join_failures"] == 1
    assert figures["loss_pct"] == pytest.approx(100 * 10 / 2000)
    assert figures["loss_pct_client_max"] == pytest.approx(1.0)
    assert figures["down_bytes_per_s_per_client"] == 1000
    assert figures["up_bytes_per_s_per_client"] == 100
    assert figures["latency_p50_ms"] == 10.0  # no window samples: the whole run
    assert client_figures(records, [1.0, 3.0])["latency_p99_ms"] == pytest.approx(2.98)


# ---------------------------------------------------------------------- the knee
def test_knee_is_the_last_step_before_the_first_failure() -> None:
    assert knee([(100, True), (150, True), (225, False), (300, True)]) == 150
    assert knee([(100, False)]) is None
    assert knee([(100, True), (200, True)]) == 200
    assert next_step(100, 100, 1.5) == 200 and next_step(1000, 100, 1.5) == 1500


def test_held_needs_budget_loss_joins_and_optionally_latency() -> None:
    ok = {"tick_p99_ms": 30.0, "loss_pct": 0.05, "join_failures": 0.0, "latency_p99_ms": 60.0}
    assert held(ok, 33.3)
    assert not held({**ok, "tick_p99_ms": 34.0}, 33.3)
    assert not held({**ok, "loss_pct": 0.2}, 33.3)
    assert not held({**ok, "join_failures": 1.0}, 33.3)
    assert not held({**ok, "tick_p99_ms": None}, 33.3)
    assert not held(ok, 33.3, latency_limit_ms=50.0)


def _report(**summary) -> dict:
    """A report as ``run_loadtest`` writes it (every figure, two targets)."""
    figures = {name: 1.0 for name in sorted(known_figures())}
    figures.update({"tick_p99_ms": 40.0, "server_bytes_out_per_s": 1.2345e6,
                    "dr_error_mean_m": 1.5e-7, "latency_samples": 2000.0, "dr_samples": 150.0,
                    "loss_pct": None, **summary})
    targets = [Requirement("tick_p99_ms", "<=", 33.3), Requirement("latency_p99_ms", "<=", 50.0)]
    return {"config": {"clients": 5, "entities": 1000, "tick_hz": 30.0, "duration": 10.0,
                       "ramp": 2.0, "behaviour": "wander", "frame_hz": 10.0, "processes": 2,
                       "trackers": 1, "haptics": 0, "prop_kind": "static", "server": None,
                       "seed": 6, "requirements": ["tick_p99_ms<=33.3"],
                       "sampling": {"intent_hz": 7.5, "dr_interval_s": 0.1}},
            "faults": {"method": "netem", "loss_pct": 1.0, "delay_ms": 0.0},
            "summary": figures, "targets": target_rows(targets, figures),
            "plots": ["tick.png", "latency.png"], "series": []}


def _rows(text: str, heading: str) -> list[list[str]]:
    """The cells of the table under ``## heading`` in report.md."""
    section = text.split(f"## {heading}\n", 1)[1].split("\n## ", 1)[0]
    return [[c.strip() for c in line.strip("|").split("|")]
            for line in section.splitlines() if line.startswith("| ")][1:]


def test_report_md_has_parameters_targets_and_figures_with_units_and_plots() -> None:
    text = markdown(_report())
    assert text.startswith("# dve load test: 5 clients, 1,000 entities, 30 Hz, 2 s ramp + "
                           "10 s measured, wander\n")
    parameters = dict(_rows(text, "Parameters"))
    assert parameters["clients"] == "5 bots over 2 worker processes (1 tracking hands)"
    assert parameters["faults"] == "loss 1 %, delay 0 ms, through netem"
    assert parameters["sampling"].startswith("7.5 extra intents per bot per second")
    assert parameters["--require"] == "`tick_p99_ms<=33.3`"
    assert _rows(text, "Targets") == [["tick time p99", "40 ms", "≤ 33.3 ms", "**MISSED**"],
                                      ["latency p99", "1 ms", "≤ 50 ms", "met"]]
    figures = {row[3]: row for row in _rows(text, "Figures")}
    assert set(figures) == {f"`{name}`" for name in known_figures()}
    assert figures["`server_bytes_out_per_s`"][:2] == ["server bytes out", "1,234,500 B/s"]
    assert figures["`dr_error_mean_m`"][1] == "0.00000015 m"
    assert figures["`loss_pct`"][1] == "n/a"
    for label, _value, meaning, _name in figures.values():
        assert "_" not in label and meaning  # a person's label and a meaning, not a key
    assert "![server tick time over the run](tick.png)" in text and "](latency.png)" in text
    assert "ramp.png" not in text
    assert "## Warnings" not in text and "Knee" not in text
    assert not re.search(r"\d[eE][-+]?\d", text)  # no scientific notation anywhere


def test_report_warns_of_figures_resting_on_too_few_samples() -> None:
    text = markdown(_report(latency_samples=122.0, dr_samples=None))
    warnings = text.split("## Warnings\n", 1)[1].split("\n## ", 1)[0]
    assert "latency p50 and p99 rest on 122 samples, fewer than the 1,000" in warnings
    assert "the DR error figures rest on 0 samples, fewer than the 100" in warnings
    rows = summary_table(_report(latency_samples=999.0))
    assert ("warning", "too few samples: latency p50 and p99 rest on 999 samples, fewer "
            "than the 1,000 they need: treat them as rough, or run longer (--duration)") in rows
    assert not [r for r in summary_table(_report()) if r[0] == "warning"]


def test_terminal_summary_marks_every_missed_target() -> None:
    report = _report()
    report["targets"] += target_rows([Requirement("tick_p99_ms", "<=", 16.7),
                                      Requirement("clients_joined", ">=", 5)], report["summary"])
    rows = dict(summary_table(report))
    assert rows["tick time p99"] == "40 ms   MISSED (target ≤ 33.3 ms, ≤ 16.7 ms)"
    assert rows["latency p99"] == "1 ms" and rows["server memory"] == "1 MiB"
    assert rows["targets"] == ("3 of 4 MISSED: tick time p99 ≤ 33.3 ms, tick time p99 "
                               "≤ 16.7 ms, clients joined ≥ 5")
    met = _report(tick_p99_ms=20.0)
    assert dict(summary_table(met))["targets"] == "all 2 met"


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e12, 1e12, allow_nan=False), st.sampled_from(sorted(FIGURES)))
def test_figures_are_written_out_to_four_digits(value: float, name: str) -> None:
    text = show(name, value)
    assert "e" not in text.split(" ")[0].lower()
    shown = float(text.split(" ")[0].replace(",", ""))
    if figure(name).unit == "":  # counts are shown whole
        assert shown == round(value)
    elif abs(value) >= 1e-9:
        assert shown == pytest.approx(value, rel=6e-4, abs=0.5 if abs(value) >= 1e3 else 0)
    assert show(name, None) == "n/a" and show(name, math.nan) == "n/a"


def test_the_knee_is_listed_with_its_steps() -> None:
    report = {**_report(), "knee": {"clients": 5, "steps": [{"clients": 5, "held": True},
                                                            {"clients": 10, "held": False}]}}
    assert "## Knee\n\nKnee: 5 clients held (steps: 5, 10 x)." in markdown(report)


@pytest.fixture
def saved_figures(monkeypatch) -> dict:
    """What each plot showed when it was saved: its title and, per line, whether the
    legend names it."""
    from matplotlib.figure import Figure

    seen: dict = {}
    save = Figure.savefig

    def spy(fig, path, *args, **kwargs):
        for ax in fig.axes:
            legend = ax.get_legend()
            if legend is not None:
                named = {t.get_text() for t in legend.get_texts()}
                lines = [line.get_label() for a in fig.axes for line in a.get_lines()]
                seen[Path(path).name] = (ax.get_title(), named, lines)
        return save(fig, path, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", spy)
    return seen


def _series(connected: list[int]) -> list[dict]:
    return [{"t": float(i + 1), "connected": float(c), "tick_p50_ms": 5.0, "tick_p99_ms": 9.0,
             "latency_p50_ms": 20.0, "latency_p99_ms": 30.0,
             "down_bytes_per_s_per_client": 2e4, "up_bytes_per_s_per_client": 900.0}
            for i, c in enumerate(connected)]


def test_plots_have_titles_and_legends_and_ramp_png_only_when_clients_varied(
        tmp_path: Path, saved_figures: dict) -> None:
    from dve.client.loadtest.plots import write_plots

    report = {**_report(), "series": _series([5, 5, 5, 5])}
    (tmp_path / "ramp.png").write_bytes(b"an earlier run's")
    paths = write_plots(tmp_path, report, 33.3, 50.0)
    assert [p.name for p in paths] == ["tick.png", "latency.png", "bandwidth.png"]
    assert not (tmp_path / "ramp.png").exists()  # all clients from the start: no ramp
    for name, (title, named, lines) in saved_figures.items():
        assert "5 clients, 1,000 entities, 30 Hz" in title, name
        assert set(lines) <= named, name  # every line in the legend
        assert "clients connected" in named
    ramped = write_plots(tmp_path, {**report, "series": _series([1, 2, 4, 5, 5])}, 33.3, 50.0)
    assert ramped[-1].name == "ramp.png" and ramped[-1].read_bytes()[:4] == b"\x89PNG"
    steps = [{"clients": c, "held": c < 20, "tick_p99_ms": c * 2.0, "latency_p99_ms": 30.0}
             for c in (10, 20)]
    knee_report = {**report, "knee": {"clients": 10, "steps": steps}}
    assert write_plots(tmp_path, knee_report, 33.3, 50.0)[-1].name == "ramp.png"
    title, named, lines = saved_figures["ramp.png"]
    assert "knee step" in title and set(lines) <= named and "step not held" in named
    assert not client_count_varied(_series([0, 3, 5])) and client_count_varied(
        _series([1, 3, 5]))


def test_a_missed_target_shows_but_exits_0_unless_required(monkeypatch, tmp_path) -> None:
    import dve.client.loadtest.main as loadtest

    monkeypatch.setattr(loadtest, "run_loadtest", lambda options, show=None: _report())
    out = CliRunner().invoke(cli, ["loadtest", "--quiet", "--out", str(tmp_path)])
    assert out.exit_code == 0, out.output
    assert "tick time p99                  40 ms   MISSED (target ≤ 33.3 ms)" in out.output
    required = CliRunner().invoke(cli, ["loadtest", "--quiet", "--out", str(tmp_path),
                                        "--require", "tick_p99_ms<=33.3"])
    assert required.exit_code == 1 and "MISSED" in required.output


def test_sampling_plans_enough_samples_for_a_default_run() -> None:
    default = LoadTestOptions(clients=20)  # dve loadtest's defaults
    s = sampling_of(default)
    intents = s.intent_hz * default.clients * default.duration
    assert intents >= LATENCY_SAMPLES_WANTED * 1.2 and s.intent_hz <= default.frame_hz
    assert (default.ramp + default.duration) / s.dr_interval_s >= DR_SAMPLES_WANTED * 1.2
    many = LoadTestOptions(clients=1000, entities=10_000, processes=2, ramp=100.0)
    assert sampling_of(many).intent_hz == 0.0  # their own turns give samples enough
    assert 0 < sampling_of(replace(many, behaviour="crowd")).intent_hz < 0.3
    assert sampling_of(many).dr_interval_s >= 10_000 / 20_000  # a big world: not too often
    plans = plan_workers(default, "127.0.0.1", 4001, "239.255.0.1", 4000)
    assert plans[0].intent_hz == s.intent_hz and plans[0].dr_sample_s == s.dr_interval_s


def test_intent_pacer_makes_a_new_wish_each_period_and_no_burst() -> None:
    import random

    pacer = IntentPacer(5.0, random.Random(3), 0.0)
    walk = np.array([1.5, 0.0, 0.0])
    wishes = [pacer.pace(f / 10, walk) for f in range(100)]  # 10 s of 10 Hz frames
    changes = sum(not np.array_equal(a, b) for a, b in itertools.pairwise(wishes))
    assert 48 <= changes <= 50
    window = [tuple(w) for w in wishes[::2][5:13]]
    assert len(set(window)) == 8  # eight paces in a row, all different
    assert all(0.96 * 1.5 <= w[0] <= 1.5 for w in wishes)  # hardly slower
    assert np.abs(np.diff([w[0] for w in wishes])).max() > 1e-3 * 5  # well over tolerance
    before = pacer.pace(9.95, walk)
    burst = [pacer.pace(t, walk) for t in (30.0, 30.001, 30.002)]  # frames after a stall
    assert not np.array_equal(before, burst[0])  # one new wish, not one per owed period
    assert all(np.array_equal(burst[0], b) for b in burst)
    assert not np.array_equal(burst[0], pacer.pace(30.1, walk))  # half a period on
    assert np.array_equal(IntentPacer(0.0, random.Random(3), 0.0).pace(9.0, walk), walk)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 0.5), min_size=10, max_size=200), st.floats(0.5, 10.0))
def test_paced_wishes_are_never_closer_than_half_a_period(gaps, hz) -> None:
    import random

    pacer = IntentPacer(hz, random.Random(1), 0.0)
    times = np.cumsum(gaps)
    wishes = [pacer.pace(t, np.array([1.5, 0.0, 0.0]))[0] for t in times]
    changed = [t for t, a, b in zip(times[1:], wishes, wishes[1:], strict=False) if a != b]
    assert all(b - a >= 0.5 / hz - 1e-9 for a, b in itertools.pairwise(changed))
    assert len(changed) <= times[-1] * hz + 1


# ---------------------------------------------------------------------- bots and plans
def test_intent_latency_matches_the_first_state_with_the_new_velocity() -> None:
    m = IntentMatcher()
    assert m.sent(1.0, [1.5, 0.0, 0.0])
    assert not m.sent(1.1, [1.5, 0.0, 0.0])  # the same wish again: no new clock
    assert m.observed(1.02, [0.0, 0.0, 0.0]) is None  # an old heartbeat state
    assert m.observed(1.04, np.float32([1.5, 0.0, 0.0])) == pytest.approx(0.04)
    assert m.observed(1.5, [1.5, 0.0, 0.0]) is None  # already answered
    m.sent(2.0, [0.0, 1.5, 0.0])
    m.sent(2.1, [-1.5, 0.0, 0.0])
    assert m.observed(2.15, [-1.5, 0.0, 0.0]) == pytest.approx(0.05)  # settles both
    assert not m.pending
    m.sent(3.0, [0.0, -1.5, 0.0])
    assert m.expire(9.0, 5.0) == 1 and m.unanswered == 1


def test_world_velocity_turns_body_axis_states_into_world_axes() -> None:
    euler = np.array([[0.7, 0.1, -0.2], [0.3, 0.0, 0.0]])
    world = np.array([[1.0, 2.0, 0.0], [1.5, 0.0, 0.0]])
    body = np.einsum("nij,nj->ni", world_to_body_matrix(euler), world)
    algorithm = np.array([DRAlgorithm.RVB, DRAlgorithm.RPW])
    back = world_velocity(np.vstack((body[0], world[1])), euler, algorithm)
    np.testing.assert_allclose(back, world, atol=1e-9)


def test_behaviours_and_plans() -> None:
    import random

    for name in ("wander", "crowd", "patrol"):
        velocity, _ = make_behaviour(name, random.Random(1), np.zeros(3)).steer(
            0.0, np.array([1.0, -6.0, 0.9]), None)
        assert 0 < np.linalg.norm(velocity) <= 3.0
    with pytest.raises(BehaviourSpecError):
        make_behaviour("run", random.Random(1))
    options = LoadTestOptions(clients=10, processes=3, ramp=5.0, trackers=2, haptics=3)
    plans = plan_workers(options, "127.0.0.1", 4001, "239.255.0.1", 4000)
    assert sorted(i for p in plans for i in p.clients) == list(range(10))
    assert sorted(t for p in plans for t in p.start_offsets) == [0.5 * i for i in range(10)]
    assert sorted(i for p in plans for i in p.trackers) == [0, 1]
    assert sorted(i for p in plans for i in p.haptics) == [7, 8, 9]
    assert all(set(p.trackers) <= set(p.clients) for p in plans)
    with pytest.raises(ValueError, match="--processes"):
        LoadTestOptions(clients=1, processes=0)


def test_generated_world_has_the_entity_count() -> None:
    doc = world_document(500)
    assert len(doc["bodies"]) == 500 and doc["bodies"][0]["shape"] == "plane"
    assert all(b["kind"] == "static" for b in doc["bodies"])
    assert world_document(3, "dynamic")["bodies"][1]["kind"] == "dynamic"
    with pytest.raises(WorldSpecError):
        world_document(0)
    with pytest.raises(WorldSpecError):
        world_document(10, "floating")


def test_relay_rewrites_only_the_welcome_port_and_source() -> None:
    welcome = WelcomePdu(nonce=1, session_token=b"t" * 16, site=2, application=1,
                         avatar=EntityId(1, 1, 5),
                         group_plan=GroupPlan(25.0, "239.255.1.0/24", 256, 3000),
                         world_hash="0" * 64, world_url="tcp://127.0.0.1:3002",
                         simulation_time=1.0, heartbeat_interval=1.0, timeout=12.0)
    (rewritten,) = decode_datagram(rewrite_welcome(welcome.encode(), 4242, "127.0.0.1:9"))
    assert rewritten.group_plan.port == 4242 and rewritten.nonce == 1
    assert rewritten.event_source == "127.0.0.1:9"
    other = HeartbeatPdu(session_token=b"t" * 16, sequence=1, sent_time=0.0).encode()
    assert rewrite_welcome(other, 4242, "127.0.0.1:9") == other
    assert rewrite_welcome(b"garbage", 4242, "127.0.0.1:9") == b"garbage"
    assert netem_argv(1.0, 20.0)[-4:] == ["loss", "1.0%", "delay", "20.0ms"]


def test_socket_drops_reads_proc_net_udp(tmp_path: Path) -> None:
    table = tmp_path / "udp"
    table.write_text(
        "   sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid"
        "  timeout inode ref pointer drops\n"
        "  1: 00000000:0BB8 00000000:0000 07 00000000:00000000 00:00000000 00000000     0"
        "        0 4242 2 0000000000000000 17\n")
    assert socket_drops(str(table)) == {4242: 17}
    assert socket_drops(str(tmp_path / "missing")) == {}


def test_netem_only_inside_a_named_namespace(tmp_path: Path) -> None:
    assert private_netns_name(str(tmp_path)) is None  # no namespace of ours listed
    assert private_netns_name(str(tmp_path / "missing")) is None


def test_server_figures_over_the_window() -> None:
    from dve.client.loadtest.report import Window, server_figures

    def sample(t: float, ticks: float, sim: float, cpu: float, slow: float) -> dict:
        status = {"ticks": ticks, "simulation_time": sim, "tick_p50_ms": 5.0,
                  "tick_p99_ms": 9.0, "overruns": slow, "rejects": 0.0,
                  "pdus_out_per_s": 100.0, "bytes_out_per_s": 1e4, "pdus_in_per_s": 10.0}
        buckets = {0.01: ticks - slow, 0.05: ticks, math.inf: ticks}
        return {"t": t, "status": status, "status_at": t, "cpu_percent": 50.0, "rss_mb": 80.0,
                "cpu_seconds": cpu, "metrics": {"tick_buckets": buckets}}

    samples = [sample(0.0, 0, 0.0, 0.0, 0), sample(1.0, 30, 1.0, 0.3, 0),
               sample(11.0, 330, 11.0, 3.3, 3)]
    f = server_figures(samples, Window(1.0, 11.0), 30.0)
    assert f["tick_rate"] == pytest.approx(30.0) and f["tick_rate_error_pct"] == pytest.approx(0.0)
    assert f["server_cpu_ms_per_tick"] == pytest.approx(10.0)  # 3 s of CPU over 300 ticks
    assert f["overruns"] == 3 and f["overrun_pct"] == pytest.approx(1.0)
    assert f["tick_p50_ms"] <= 10.0 and f["tick_max_ms"] == pytest.approx(50.0)
    assert f["status_tick_p99_ms"] == 9.0
    lagging = [sample(0.0, 0, 0.0, 0.0, 0), sample(10.0, 200, 8.0, 1.0, 0)]
    assert server_figures(lagging, Window(0.0, 10.0), 30.0)["tick_rate"] == pytest.approx(24.0)


def test_state_bundle_fast_path_finds_the_own_avatar() -> None:
    from dve.client.loadtest.bot import is_state_bundle, own_state_offset
    from dve.protocol.batch import ESPDU_SIZE, EntityStateBatch, encode_entity_states

    batch = EntityStateBatch.zeros(3)
    batch.entity_id[:] = [[1, 1, 7], [1, 1, 8], [1, 1, 7]]
    batch.linear_velocity[:] = [[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]]
    batch.location[:, 0] = [1.0, 2.0, 3.0]
    block = encode_entity_states(batch)
    assert is_state_bundle(block, 3)
    assert own_state_offset(block, b"\x00\x01\x00\x01\x00\x07") == 2 * ESPDU_SIZE  # the last
    assert own_state_offset(block, b"\x00\x01\x00\x01\x00\x08") == ESPDU_SIZE
    assert own_state_offset(block, b"\x00\x01\x00\x01\x00\x09") == -1
    forged = bytearray(block)
    forged[ESPDU_SIZE + 2] = 2  # a Fire PDU's type byte in the middle
    assert not is_state_bundle(bytes(forged), 3)
    short = bytearray(block)
    short[2 * ESPDU_SIZE + 9] = 100  # a length field that is not 144
    assert not is_state_bundle(bytes(short), 3)


def test_knee_search_bisects_between_the_last_hold_and_the_first_failure(
        monkeypatch, tmp_path) -> None:
    """With ``refine`` the doubling search goes back between the last count that held and
    the first that did not; the knee is the largest count held below every failure."""
    import dve.client.loadtest.main as loadtest

    tried: list[int] = []

    def fake_run(options, show=None):
        tried.append(options.clients)
        summary = {"tick_p99_ms": 20.0 if options.clients <= 230 else 40.0, "loss_pct": 0.0,
                   "join_failures": 0.0, "latency_p99_ms": 30.0}
        return {"summary": summary, "series": [], "config": {}, "clients": []}

    monkeypatch.setattr(loadtest, "run_loadtest", fake_run)
    monkeypatch.setattr(loadtest, "_finish", lambda options, report: report)
    report = loadtest.find_knee(LoadTestOptions(clients=100, out=tmp_path), step=100,
                                factor=2.0, refine=2)
    assert tried == [100, 200, 400, 300, 250]
    assert report["knee"]["clients"] == 200
    assert knee([(c, c <= 230) for c in tried]) == 200


def test_a_step_the_load_generator_cannot_run_counts_as_not_held(monkeypatch, tmp_path) -> None:
    import dve.client.loadtest.main as loadtest

    def fake_run(options, show=None):
        if options.clients > 200:
            raise loadtest.LoadTestError("200 of 400 clients never reported")
        return {"summary": {"tick_p99_ms": 20.0, "loss_pct": 0.0, "join_failures": 0.0},
                "series": [], "config": {}, "clients": []}

    monkeypatch.setattr(loadtest, "run_loadtest", fake_run)
    monkeypatch.setattr(loadtest, "_finish", lambda options, report: report)
    report = loadtest.find_knee(LoadTestOptions(clients=100, out=tmp_path), step=100,
                                factor=2.0)
    assert report["knee"]["clients"] == 200
    assert [s["held"] for s in report["knee"]["steps"]] == [True, True, False]


@pytest.mark.parametrize(("takes_s", "samples"), [(0.0, {10, 11}), (0.15, {4})])
def test_dr_samples_come_at_their_interval_and_take_at_most_half_the_time(
        monkeypatch, takes_s: float, samples: set[int]) -> None:
    """A probe whose snapshots come back at once is sampled every interval (0.1 s); one
    whose snapshots take 150 ms (a busy machine) waits as long again before the next, not
    back to back. The clock is a fake one that sleeps move."""
    import asyncio
    from types import SimpleNamespace

    import dve.client.loadtest.worker as loadtest_worker

    now = [0.0]
    real_sleep = asyncio.sleep

    async def sleep(seconds: float) -> None:
        now[0] += max(0.0, seconds)
        await real_sleep(0)

    monkeypatch.setattr(loadtest_worker, "time", SimpleNamespace(monotonic=lambda: now[0]))
    monkeypatch.setattr(asyncio, "sleep", sleep)

    async def sample_dr_error() -> dict:
        await asyncio.sleep(takes_s)
        return {"all_error_mean": 0.0}

    worker = loadtest_worker.Worker(loadtest_worker.WorkerPlan(
        worker=0, clients=[0], start_offsets=[0.0], stop_offset=1.0, dr_sample_s=0.1))
    worker.joined.append(SimpleNamespace(role=SimpleNamespace(probe=True),
                                         sample_dr_error=sample_dr_error))
    asyncio.run(worker._sample_dr(1.0))
    assert len(worker._take_dr()) in samples
