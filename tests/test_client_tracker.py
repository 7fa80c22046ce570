"""The tracking client: BVH reading, sources, Kalman filtering with hold and loss, and a
tracker's avatar seen by an observer through the real server."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.devices.bvh_motion import BvhError, load_bvh, parse_bvh
from dve.client.devices.deepmimic import DEFAULT_JOINTS, load_deepmimic
from dve.client.devices.tracker import FilterSettings, TrackerFilter, run_tracker
from dve.client.devices.tracker_sources import BvhSource, LineSource, SyntheticSource, TrackerSample
from dve.sim import quat

from client_fake_server import FakeServer
from netns import NetNamespace

BVH = Path(__file__).parent / "data" / "client_walk.bvh"
START_S = 40.0  # a cold server start takes seconds, more on a loaded machine


def test_bundled_bvh_plays() -> None:
    motion = load_bvh(BVH, scale=0.01)
    assert motion.frames == 5 and motion.frame_time == 0.25
    source = BvhSource.of(motion, ["Head", "LeftHand", "RightHand"])
    start, later = source.sample(0.0), source.sample(0.5)
    assert np.allclose(start.position[0], [0, 0, 1.6])  # Y-up 1.6 m head, now Z-up
    assert np.allclose(start.position[1], [0.2, 0, 1.4])
    assert np.allclose(later.position[0], [0, -0.5, 1.6])  # BVH +Z (forward) is dve -Y
    # the root turned 90 degrees about the vertical: the left hand now points along +Y
    assert np.allclose(later.position[1] - later.position[0], [0, 0.2, -0.2], atol=1e-9)
    yaw = quat.rotate(later.orientation[0], np.array([1.0, 0.0, 0.0]))
    assert np.allclose(yaw, [0, 1, 0], atol=1e-9)
    assert np.allclose(source.sample(motion.duration).position, start.position)  # loops


@pytest.mark.parametrize("text", [
    "ROOT Hips {",
    BVH.read_text().replace("Frames: 5", "Frames: 6"),
    BVH.read_text().replace("Zrotation", "Wrotation", 1),
])
def test_bad_bvh(text: str) -> None:
    with pytest.raises(BvhError):
        parse_bvh(text)


def test_line_protocol_reports() -> None:
    source = LineSource(sensors=2)
    source.feed("T 0 1 2 3 0 0 0 2 5.5\nB 3 1\nA 0 -0.5\nT 1 nan 0 0 0 0 0 1\nX 1\n# note\n", 1.0)
    sample = source.sample(1.0)
    assert sample.valid.tolist() == [True, False] and source.rejected == 2
    assert np.allclose(sample.position[0], [1, 2, 3]) and np.allclose(sample.orientation[0],
                                                                      [0, 0, 0, 1])
    assert sample.buttons == (False, False, False, True) and sample.analog == (-0.5,)
    assert not source.sample(1.1).valid.any()  # nothing fresh since


def test_kalman_filter_smooths_jitter_then_holds_and_loses() -> None:
    rng = np.random.default_rng(0)
    source = SyntheticSource()
    dt = 1 / 120
    settings = FilterSettings(measurement_noise=1e-4, hold=0.2)
    noisy = lambda t: TrackerSample(  # noqa: E731
        t, source.sample(t).position + rng.normal(0, 0.01, (3, 3)),
        source.sample(t).orientation, np.ones(3, bool))
    filt = TrackerFilter(noisy(0.0), settings)
    raw_err, filtered_err = [], []
    for k in range(1, 240):
        t = k * dt
        sample = noisy(t)
        poses = filt.step(sample)
        truth = source.sample(t).position
        if k > 60:
            raw_err.append(np.linalg.norm(sample.position - truth, axis=1).mean())
            filtered_err.append(np.linalg.norm(poses.position - truth, axis=1).mean())
    assert np.mean(filtered_err) < 0.7 * np.mean(raw_err)
    held = poses.position.copy()
    for k in range(240, 240 + 36):  # 0.3 s of dropout of every sensor
        silent = TrackerSample(k * dt, np.zeros((3, 3)), np.tile(quat.IDENTITY, (3, 1)),
                               np.zeros(3, bool))
        poses = filt.step(silent)
        if (k - 239) * dt < 0.2:
            assert not poses.lost.any() and np.allclose(poses.position, held)
    assert poses.lost.all()


def test_latency_prediction_leads_the_filter() -> None:
    source = SyntheticSource()
    plain = TrackerFilter(source.sample(0.0), FilterSettings())
    ahead = TrackerFilter(source.sample(0.0), FilterSettings(latency=0.05))
    for k in range(1, 120):
        sample = source.sample(k / 120)
        p_plain, p_ahead = plain.step(sample).position, ahead.step(sample).position
    future = source.sample(119 / 120 + 0.05).position
    assert np.linalg.norm(p_ahead[0] - future[0]) < 0.5 * np.linalg.norm(p_plain[0] - future[0])


def path_checker(observer: Client, key: int, window: float):
    """Records published head positions and, at each publish, how far what the observer
    shows is from the path the head took in the last ``window`` seconds (so a loaded
    machine's scheduling delays do not count as tracking error)."""
    published: list[tuple[float, np.ndarray]] = []
    errors: list[float] = []

    def check(now: float, pdu) -> None:
        published.append((now, np.array(pdu.sensors[0].position)))
        frame = observer.frame(now)
        row = frame.find(key)
        if row >= 0 and now - published[0][0] > 1.0:
            recent = np.array([p for t, p in published if t >= now - window])
            errors.append(float(np.linalg.norm(recent - frame.position[row], axis=1).min()))

    return published, errors, check


@pytest.mark.netns
async def test_tracked_avatar_follows_the_path_fake_server(netns: NetNamespace) -> None:
    server = await FakeServer.start()
    server.tick_every(0.02)
    try:
        config = ClientConfig(control_port=server.control_port, join_timeout=2.0)
        async with Client(replace(config, name="observer")) as observer, \
                Client(replace(config, name="tracked", wants_avatar=True)) as tracked:
            await server.publish_states()
            published, errors, check = path_checker(observer, tracked.avatar_key, window=0.5)
            stats = await run_tracker(tracked, SyntheticSource(radius=2.0), rate=120.0,
                                      duration=2.5, on_publish=check)
            assert stats.published > 60 and stats.lost_reports == 0
            assert len(errors) > 30
            # a publish every 20 ms with the tracker's own velocity: the observer's dead
            # reckoning stays within centimetres of the path
            assert np.percentile(errors, 95) < 0.1, f"p95 {np.percentile(errors, 95):.3f} m"
            path = np.array([p for _, p in published])
            assert np.ptp(path[:, 0]) > 2.0  # it really walked
    finally:
        await server.close(stop_freeze=False)


@pytest.mark.netns
async def test_tracked_avatar_follows_the_path_real_server(netns: NetNamespace,
                                                       tmp_path: Path) -> None:
    log = (tmp_path / "server.log").open("ab")
    server = netns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0"],
                         stdout=log, stderr=subprocess.STDOUT)
    try:
        config = ClientConfig(join_timeout=START_S)
        async with Client(replace(config, name="observer")) as observer, \
                Client(replace(config, name="tracked", wants_avatar=True)) as tracked:
            key = tracked.avatar_key
            published, errors, check = path_checker(observer, key, window=0.5)
            await run_tracker(tracked, SyntheticSource(radius=2.0), rate=120.0, duration=3.0,
                              on_publish=check)
            # the server re-publishes when dead reckoning strays 1 m (the DIS default);
            # smoothing and a tick of latency add a little on top
            assert np.percentile(errors, 95) < 1.0 + 0.3, f"p95 {np.percentile(errors, 95):.2f}"
            start, end = published[0][1], published[-1][1]
            await asyncio.sleep(1.5)
            frame = observer.frame()
            seen = frame.position[frame.find(key)]
            assert np.linalg.norm(seen - end) < np.linalg.norm(start - end) - 1.0
    finally:
        server.terminate()
        server.wait(10)


def test_deepmimic_walk_clip_or_a_clear_error() -> None:
    try:
        import pybullet_data  # noqa: F401
    except ImportError:
        with pytest.raises(BvhError, match="pybullet, which is not installed"):
            load_deepmimic("walk")
        return
    motion = load_deepmimic("walk")
    source = BvhSource.of(motion, DEFAULT_JOINTS)
    times = np.arange(0.0, 3 * motion.duration, 1 / 120)
    head = np.array([source.sample(t).position[0] for t in times])
    assert head[:, 2].min() > 1.3 and head[:, 2].max() < 1.7  # a standing adult's head
    speed = np.linalg.norm(np.diff(head, axis=0), axis=1) * 120
    assert 0.7 < speed.mean() < 1.5 and speed.max() < 2.0  # a walk, no jump at the loops
    hands = source.sample(0.3).position[1:]
    assert np.all(hands[:, 2] < head[0, 2] - 0.3)
    with pytest.raises(BvhError, match="no DeepMimic clip"):
        load_deepmimic("moonwalk")


@pytest.mark.netns
async def test_udp_line_source_feeds_reports(netns: NetNamespace) -> None:
    from dve.client.devices.tracker_main import feed_udp
    from dve.protocol.transport import UdpEndpoint

    source = LineSource(sensors=1)
    feeder = asyncio.create_task(feed_udp(source, 3990, "127.0.0.1", lambda: 5.0))
    try:
        async with await UdpEndpoint.open() as bridge:
            for _ in range(100):  # until the feeder's socket is bound and has read a line
                await bridge.send([b"T 0 1 2 3 0 0 0 1\nB 0 1\n"], ("127.0.0.1", 3990))
                await asyncio.sleep(0.01)
                if source.fresh[0]:
                    break
        sample = source.sample(5.0)
        assert sample.valid.tolist() == [True] and np.allclose(sample.position[0], [1, 2, 3])
        assert sample.buttons == (True,) and source.stamp[0] == 5.0
    finally:
        feeder.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await feeder
