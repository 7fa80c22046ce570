"""`dve status` and the Prometheus endpoint of a real server; pidfile and SIGHUP reload."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import urllib.request

import pytest

from dve.protocol.extension import HeartbeatPdu

from test_server_support import DEFAULT_WORLD_ENTITIES, TestClient, run_server

pytestmark = pytest.mark.netns


async def test_status_metrics_pidfile_and_reload(netns, tmp_path) -> None:
    pidfile = tmp_path / "dve.pid"
    config = tmp_path / "dve.toml"
    config.write_text("[server]\ntick_hz = 30.0\nrate_pdus = 600.0\n")
    with run_server(netns, "--config", str(config), "--metrics-port", "9300",
                    "--pidfile", str(pidfile), "--log-json") as server:
        assert int(pidfile.read_text()) == server.process.pid
        async with TestClient.connect("s") as client:
            welcome = await client.join()
            await client.heartbeat()
            await client.send(HeartbeatPdu(session_token=welcome.session_token, sequence=1,
                                           sent_time=0.0), counter=1)  # a replay
            await asyncio.sleep(1.5)
            done = await asyncio.to_thread(netns.run, [sys.executable, "-m", "dve", "status",
                                                       "--json"], timeout=20)
            assert done.returncode == 0, done.stderr
            stats = json.loads(done.stdout)
            assert stats["entities"] == DEFAULT_WORLD_ENTITIES + 1 and stats["clients"] == 1
            assert 5 < stats["tick_rate"] <= 31 and stats["tick_p99_ms"] > 0
            assert stats["rejects"] >= 1 and stats["pdus_out_per_s"] > 0
            text = await asyncio.to_thread(
                lambda: urllib.request.urlopen("http://127.0.0.1:9300/metrics", timeout=5)
                .read().decode())
        for name in ("dve_tick_seconds_count", "dve_tick_overruns_total",
                     'dve_entities{kind="dynamic"}', "dve_clients", "dve_pdus_in_total",
                     "dve_pdus_out_total", "dve_bytes_out_total",
                     'dve_rejects_total{reason="replay"}',
                     "dve_multicast_groups", "dve_snapshot_requests_total",
                     "dve_recovery_requests_total", 'dve_tick_stage_seconds_total{stage="step"}',
                     'dve_tick_stage_seconds_total{stage="drain"}'):
            assert name in text, name
        config.write_text("[server]\ntick_hz = 30.0\nrate_pdus = 50.0\n")
        os.kill(server.process.pid, signal.SIGHUP)
        await asyncio.sleep(0.5)
        server.stop()
        lines = [json.loads(line) for line in server.log().splitlines()]
    assert {"event": "reloaded", "changed": "rate_pdus"}.items() <= next(
        line for line in lines if line["event"] == "reloaded").items()
    assert not pidfile.exists()


def test_bad_configuration_exits_2_with_the_setting_named(netns) -> None:
    done = netns.run([sys.executable, "-m", "dve", "server", "--tick-hz", "-5"], timeout=20)
    assert done.returncode == 2 and "tick_hz" in done.stderr
    done = netns.run([sys.executable, "-m", "dve", "server"], timeout=20,
                     env={**os.environ, "DVE_TICK_HZX": "3"})
    assert done.returncode == 2 and "DVE_TICK_HZX" in done.stderr
