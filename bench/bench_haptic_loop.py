"""Haptic servo loop timing with the client connected and receiving.

Starts ``dve server`` on the loopback interface (TTL 0, ports apart from the defaults),
joins it with a haptic client whose virtual tool presses a crate, and measures the servo
loop over the run (at real-time priority, as ``dve haptic --realtime``): achieved rate and
the period error |actual period - 1 ms| (p50, p99, max). The peer is the plain way to write
such a loop in Python: a thread that calls ``time.sleep(period)`` (no spin, no real-time
priority, sharing the client's GIL), measured in the same conditions. Target (issue 7):
1,000 Hz +/- 1 % with p99 period error <= 0.2 ms.

    python bench/bench_haptic_loop.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.devices.haptic import HapticSettings, run_haptic
from dve.client.devices.haptic_drivers import VirtualDevice, press_path
from dve.client.devices.haptic_main import default_target
from dve.client.devices.servo import ServoLoop, ServoStats
from dve.protocol.transport import new_event_loop

PORT, CONTROL, SNAPSHOT = 3200, 3201, 3202
GROUP = "239.255.0.201"


def start_server() -> subprocess.Popen:
    argv = [sys.executable, "-m", "dve", "server", "--metrics-port", "0", "--port", str(PORT),
            "--control-port", str(CONTROL), "--snapshot-port", str(SNAPSHOT),
            "--group-base", GROUP, "--log-level", "warning"]
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


async def receive_while(client: Client, seconds: float) -> None:
    """Keep the client busy as a frame loop would: smooth the world at 60 Hz."""
    end = client.clock() + seconds
    while client.clock() < end:
        client.frame()
        await asyncio.sleep(1 / 60)


async def measure(seconds: float) -> tuple[ServoStats, ServoStats, dict[str, float]]:
    config = ClientConfig(control_port=CONTROL, session_group=GROUP, session_port=PORT,
                          name="bench-haptic", wants_avatar=True, join_timeout=60.0,
                          snapshot_timeout=30.0)
    async with Client(config) as client:
        print(f"joined; phase 1/2: plain sleep loop for {seconds:g} s", flush=True)
        peer = ServoLoop(lambda now: None, spin=0.0, realtime=False)
        peer.start()
        await receive_while(client, seconds)
        peer.stop()
        print(f"phase 2/2: dve servo process (virtual tool on a crate) for {seconds:g} s",
              flush=True)
        device = VirtualDevice(press_path(default_target(client)))

        async def frames() -> None:
            await receive_while(client, seconds)

        framing = asyncio.create_task(frames())
        # as `dve haptic --realtime`: the figure is the servo's best (SCHED_FIFO where
        # permitted; off by default, since it runs ahead of a server on the same machine)
        stats = await run_haptic(client, device, HapticSettings(realtime=True),
                                 duration=seconds)
        await framing
        traffic = client.summary()
        traffic.update(published=float(stats.published), feedbacks=float(stats.feedbacks),
                       contacts=float(stats.contacts))
        return peer.stats(), stats.servo, traffic


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 s per phase instead of 10 s")
    parser.add_argument("--json", dest="json_path", help="write the results here")
    args = parser.parse_args()
    seconds = 2.0 if args.quick else 10.0
    server = start_server()
    try:
        with asyncio.Runner(loop_factory=new_event_loop) as runner:
            peer, servo, traffic = runner.run(measure(seconds))
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
    rows = [("plain sleep loop (peer)", peer), ("dve servo process", servo)]
    print(f"{'loop':26} {'rate Hz':>9} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'skipped':>8}")
    for name, s in rows:
        print(f"{name:26} {s.rate:9.1f} {s.error_p50 * 1e3:8.3f} {s.error_p99 * 1e3:8.3f} "
              f"{s.error_max * 1e3:8.3f} {s.skipped:8d}")
    ratio = peer.error_p99 / servo.error_p99 if servo.error_p99 > 0 else float("inf")
    print(f"p99 period error: dve {ratio:.1f}x lower than the plain loop; client received "
          f"{traffic['pdus_per_s']:.0f} PDU/s, published {traffic['published']:.0f} HapticState, "
          f"{traffic['feedbacks']:.0f} ForceFeedback; servo SCHED_FIFO={servo.realtime}")
    rate_error = abs(servo.rate - 1000.0) / 10.0
    metrics = {
        "rate_hz": servo.rate, "rate_error_pct": rate_error,
        "period_error_p50_ms": servo.error_p50 * 1e3, "period_error_p99_ms": servo.error_p99 * 1e3,
        "period_error_max_ms": servo.error_max * 1e3, "skipped_ticks": float(servo.skipped),
        "work_p99_ms": servo.work_p99 * 1e3, "peer_rate_hz": peer.rate,
        "peer_period_error_p99_ms": peer.error_p99 * 1e3,
        "peer_period_error_max_ms": peer.error_max * 1e3, "p99_ratio_vs_peer": ratio,
        "received_pdus_per_s": traffic["pdus_per_s"], "seconds": seconds,
    }
    targets = {
        "rate_error_pct": {"value": rate_error, "op": "<=", "target": 1.0},
        "period_error_p99_ms": {"value": servo.error_p99 * 1e3, "op": "<=", "target": 0.2},
    }
    if args.json_path:
        with open(args.json_path, "w") as handle:
            json.dump({"benchmark": "haptic_loop", "metrics": metrics, "targets": targets},
                      handle, indent=2)


if __name__ == "__main__":
    main()
