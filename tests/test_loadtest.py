"""dve loadtest: the CI run (20 clients, 500 entities, 5 s in a private namespace) has every
figure filled and plausible; --require gates the exit code; faults go through netem or the
relay; and the report arithmetic (histogram quantiles, loss, knee, requirements) on its own."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.cli import cli
from dve.client.loadtest import LoadTestOptions, plan_workers
from dve.client.loadtest_bot import BehaviourSpecError, make_behaviour
from dve.client.loadtest_faults import netem_argv, private_netns_name, rewrite_welcome
from dve.client.loadtest_latency import IntentMatcher, world_velocity
from dve.client.loadtest_report import (
    Requirement,
    RequirementError,
    client_figures,
    failed_requirements,
    held,
    highest_bucket,
    histogram_quantile,
    knee,
    known_figures,
    markdown,
    next_step,
)
from dve.client.loadtest_server import parse_metrics
from dve.client.loadtest_worker import socket_drops
from dve.client.loadtest_world import WorldSpecError, world_document
from dve.protocol.codec import decode_datagram
from dve.protocol.extension import GroupPlan, HeartbeatPdu, WelcomePdu
from dve.protocol.records import EntityId
from dve.sim.dead_reckoning import DRAlgorithm
from dve.sim.orientation import world_to_body_matrix

from netns import NetNamespace

PLOTS = ("tick.png", "latency.png", "bandwidth.png", "ramp.png")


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
    assert s["latency_samples"] >= 5
    assert s["loss_pct"] <= 1.0
    assert s["tick_rate_error_pct"] <= 5.0
    assert 0 < s["tick_p50_ms"] <= s["tick_p99_ms"]
    assert s["down_bytes_per_s_per_client"] > s["up_bytes_per_s_per_client"] > 0
    assert s["server_cpu_pct"] > 0 and s["server_rss_mb"] > 0
    assert s["workers_cpu_pct"] > 0 and s["workers_rss_mb"] > 0
    assert s["dr_samples"] >= 1 and 0 <= s["dr_error_mean_m"] <= s["dr_error_max_m"] < 5
    assert s["entities"] == 500
    assert report["faults"]["method"] == "none"
    assert len(report["clients"]) == 20
    assert all(r["rx_datagrams"] > 0 for r in report["clients"])
    assert sum(r["tracker"] for r in report["clients"]) == 2
    for name in PLOTS:
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    table = (out / "report.md").read_text()
    assert "| tick_p99_ms |" in table and "| latency_p99_ms |" in table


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


def test_markdown_table_marks_failed_targets() -> None:
    report = {"config": {"clients": 5, "entities": 10, "tick_hz": 30.0, "duration": 1.0,
                         "ramp": 0.0},
              "faults": {"method": "none"}, "summary": {"tick_p99_ms": 40.0, "loss_pct": None},
              "targets": [{"name": "tick_p99_ms", "op": "<=", "value": 33.3, "ok": False}],
              "knee": {"clients": 5, "steps": [{"clients": 5, "held": True},
                                               {"clients": 10, "held": False}]}}
    text = markdown(report)
    assert "| tick_p99_ms | 40 | <= 33.3 | **no** |" in text
    assert "| loss_pct | n/a |" in text and "Knee: 5 clients held (steps: 5, 10 x)" in text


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
    from dve.client.loadtest_report import Window, server_figures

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
    from dve.client.loadtest_bot import is_state_bundle, own_state_offset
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
    import dve.client.loadtest as loadtest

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
    import dve.client.loadtest as loadtest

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
