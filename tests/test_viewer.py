"""The browser viewer (`dve view`): frame codec, latest-frame slots, the page's socket, the
scene and the camera's groups; end to end, a real server, two bot avatars and `dve view`
in a private network namespace, with headless Chromium driven over the DevTools protocol."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aiohttp import ClientSession, WSMsgType
from aiohttp.test_utils import TestClient, TestServer
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.membership import CellMembership
from dve.client.remote import entity_key
from dve.client.viewer.feed import FeedItem, Versioned, ViewerFeed
from dve.client.viewer.frames import FrameFormatError, decode_frame, encode_frame
from dve.client.viewer.http import PageHub, ViewerCommandError, viewer_app
from dve.client.viewer.interest import ViewMembership
from dve.client.viewer.kinds import KindedEntities
from dve.client.viewer.scene import WorldScene
from dve.client.viewer.slot import LatestFrameSlot, SlotClosed
from dve.client.world import file_hash, match_world
from dve.protocol.batch import EntityStateBatch
from dve.protocol.enums import EntityKind
from dve.protocol.extension import GroupPlan, WelcomePdu
from dve.protocol.pdus import CollisionPdu
from dve.protocol.records import EntityId, EventId, Vector3Float
from dve.sim.physics.worldfile import load_default_world

from netns import NetNamespace

CULTURAL = EntityKind.CULTURAL_FEATURE
PLAN = GroupPlan(25.0, "239.255.1.0/24", 256, 3000)
THRESHOLD = 1.0  # m: the server's (DIS default) dead-reckoning position threshold
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")

# ------------------------------------------------------------------ frame codec

finite = st.floats(-1e6, 1e6, width=32)
block = st.integers(0, 6).flatmap(lambda cols: arrays(
    np.float32, st.tuples(st.integers(0, 20), st.just(max(cols, 1))), elements=finite))
tags = st.text(st.characters(min_codepoint=32, max_codepoint=126), min_size=4, max_size=4)


@given(sequence=st.integers(0, 2**32 - 1), time_s=st.floats(-1e9, 1e9),
       roster=st.integers(0, 2**32 - 1), blocks=st.dictionaries(tags, block, max_size=6))
def test_frame_round_trip(sequence: int, time_s: float, roster: int,
                          blocks: dict[str, np.ndarray]) -> None:
    data = encode_frame(sequence, time_s, roster, blocks)
    assert len(data) % 4 == 0  # every block starts 4-byte aligned for Float32Array views
    frame = decode_frame(data)
    assert (frame.sequence, frame.time, frame.roster) == (sequence, time_s, roster)
    assert list(frame.blocks) == list(blocks)
    for name, values in blocks.items():
        np.testing.assert_array_equal(frame.blocks[name], values)


@settings(max_examples=60)
@given(blocks=st.dictionaries(tags, block, min_size=1, max_size=3), data=st.data())
def test_frame_cut_short_or_padded_is_refused(blocks: dict[str, np.ndarray],
                                              data: st.DataObject) -> None:
    frame = encode_frame(1, 0.0, 1, blocks)
    cut = data.draw(st.integers(0, len(frame) - 1))
    with pytest.raises(FrameFormatError):
        decode_frame(frame[:cut])
    with pytest.raises(FrameFormatError):
        decode_frame(frame + b"\0\0\0\0")


def test_frame_layout_is_little_endian_float32_blocks() -> None:
    data = encode_frame(7, 1.5, 3, {"pos ": np.array([[1.0, 2.0, 3.0]]),
                                    "age ": np.array([0.25, 0.5])})
    assert data[:4] == b"DVEF" and int.from_bytes(data[4:8], "little") == 7
    assert data[24:28] == b"pos " and int.from_bytes(data[28:32], "little") == 1
    assert int.from_bytes(data[32:36], "little") == 3
    assert np.frombuffer(data[36:48], "<f4").tolist() == [1.0, 2.0, 3.0]
    assert decode_frame(data).blocks["age "].shape == (2, 1)


def test_frame_rejects_bad_tags_and_magic() -> None:
    with pytest.raises(FrameFormatError, match="4 ASCII"):
        encode_frame(0, 0.0, 0, {"position": np.zeros(3)})
    with pytest.raises(FrameFormatError, match="1-D or 2-D"):
        encode_frame(0, 0.0, 0, {"cube": np.zeros((2, 2, 2))})
    with pytest.raises(FrameFormatError, match="magic"):
        decode_frame(b"XXXX" + encode_frame(0, 0.0, 0, {})[4:])


# ------------------------------------------------------------------ latest-frame slot


async def test_slot_keeps_only_the_latest_frame_until_the_page_asks() -> None:
    slot: LatestFrameSlot[int] = LatestFrameSlot()
    assert slot.ready
    slot.put(1)
    assert not slot.ready and await slot.take() == 1  # a fresh page may take one unasked
    assert not slot.ready  # drawing it: no new frame is wanted until the page asks
    for item in range(2, 7):
        slot.put(item)  # the page is still drawing frame 1
    waiter = asyncio.create_task(slot.take())
    await asyncio.sleep(0.01)
    assert not waiter.done()  # no ack yet: nothing is sent, however many frames came
    slot.ack()
    assert await asyncio.wait_for(waiter, 1.0) == 6
    assert (slot.offered, slot.delivered, slot.dropped) == (6, 2, 4)
    assert slot.ready is False
    slot.ack()
    slot.ack()  # credits do not pile up past the limit
    assert slot.ready
    slot.put(7)
    assert await slot.take() == 7
    slot.put(8)
    late = asyncio.create_task(slot.take())
    await asyncio.sleep(0.01)
    assert not late.done()


async def test_slot_close_wakes_the_sender() -> None:
    slot: LatestFrameSlot[int] = LatestFrameSlot()
    waiter = asyncio.create_task(slot.take())
    await asyncio.sleep(0)
    slot.close()
    with pytest.raises(SlotClosed):
        await asyncio.wait_for(waiter, 1.0)
    with pytest.raises(ValueError):
        LatestFrameSlot(credit_limit=0)


# ------------------------------------------------------------------ the page's socket


def _item(sequence: int, roster: int = 1) -> FeedItem:
    frame = encode_frame(sequence, float(sequence), roster, {"pos ": np.zeros((0, 3))})
    return FeedItem(Versioned(1, json.dumps({"type": "world"})),
                    Versioned(roster, json.dumps({"type": "roster", "version": roster})), frame)


async def test_socket_sends_world_roster_then_frames_only_when_asked() -> None:
    hub = PageHub()
    commands: list[dict[str, Any]] = []

    async def handle(command: dict[str, Any]) -> None:
        if command["type"] != "focus":
            raise ViewerCommandError(f"unknown command {command['type']!r}")
        commands.append(command)

    async with TestClient(TestServer(viewer_app(hub, handle))) as http:
        page = await http.get("/")
        assert page.status == 200 and "viewer.js" in await page.text()
        script = await http.get("/static/three.module.min.js")
        assert script.status == 200
        ws = await http.ws_connect("/ws")
        for _ in range(50):
            if len(hub):
                break
            await asyncio.sleep(0.01)
        hub.broadcast(_item(1))
        kinds = [json.loads((await ws.receive(1.0)).data)["type"] for _ in range(2)]
        assert kinds == ["world", "roster"]
        first = await ws.receive(1.0)
        assert first.type == WSMsgType.BINARY and decode_frame(first.data).sequence == 1
        assert not hub.wanted()  # the page draws frame 1: the viewer need not build more
        for sequence in range(2, 9):
            hub.broadcast(_item(sequence))  # the page has not asked: these replace each other
        with pytest.raises(asyncio.TimeoutError):
            await ws.receive(0.2)
        await ws.send_str(json.dumps({"type": "next"}))
        latest = await ws.receive(1.0)
        await ws.send_str(json.dumps({"type": "next"}))
        await _until("the page's request", lambda: asyncio.sleep(0, hub.wanted()), 1.0, 0.01)
        assert decode_frame(latest.data).sequence == 8
        assert hub.dropped() == 6  # frames 2 .. 7, each replaced by the next
        hub.broadcast(_item(9, roster=2))
        await ws.send_str(json.dumps({"type": "next"}))
        assert json.loads((await ws.receive(1.0)).data)["version"] == 2  # new roster first
        assert decode_frame((await ws.receive(1.0)).data).sequence == 9
        await ws.send_str(json.dumps({"type": "focus", "position": [1, 2, 0]}))
        await ws.send_str("not json")
        await ws.send_str(json.dumps({"type": "warp"}))
        errors = [json.loads((await ws.receive(1.0)).data) for _ in range(2)]
        assert [e["type"] for e in errors] == ["error", "error"]
        assert commands == [{"type": "focus", "position": [1, 2, 0]}]
        assert hub.rejected["bad_command"] == 2
        await ws.close()
        for _ in range(50):
            if not len(hub):
                break
            await asyncio.sleep(0.01)
        assert len(hub) == 0


async def test_many_pages_one_slow_page_drops_and_the_others_do_not() -> None:
    hub = PageHub()

    async def refuse(command: dict[str, Any]) -> None:
        raise ViewerCommandError("no commands here")

    async with TestClient(TestServer(viewer_app(hub, refuse))) as http:
        fast, slow = await http.ws_connect("/ws"), await http.ws_connect("/ws")
        await _until("both pages", lambda: asyncio.sleep(0, len(hub) == 2), 2.0, 0.01)
        got: list[int] = []
        for sequence in range(1, 11):
            hub.broadcast(_item(sequence))
            while True:  # the fast page takes every frame and asks for the next
                message = await fast.receive(1.0)
                if message.type == WSMsgType.BINARY:
                    got.append(decode_frame(message.data).sequence)
                    break
            await fast.send_str(json.dumps({"type": "next"}))
            await _until("the fast page's request", lambda: asyncio.sleep(
                0, any(s.ready for s in hub.slots)), 1.0, 0.01)
        assert got == list(range(1, 11))
        slow_frames = []
        while True:  # the slow page never asked again: one frame, then nothing
            try:
                message = await slow.receive(0.2)
            except TimeoutError:
                break
            if message.type == WSMsgType.BINARY:
                slow_frames.append(decode_frame(message.data).sequence)
        assert slow_frames == [1]
        assert sorted(slot.dropped for slot in hub.slots) == [0, 8]  # 2 .. 9 replaced by 10
        assert all(slot.offered == 10 for slot in hub.slots)
        await fast.close()
        await slow.close()
        await _until("both pages gone", lambda: asyncio.sleep(0, not len(hub)), 2.0, 0.01)
        assert hub.dropped() == 8 and hub.pages_seen == 2  # counts outlive the pages


def test_the_viewer_insists_on_multicast() -> None:
    from dve.client.viewer.main import ViewerError, observer_config

    assert observer_config(ClientConfig(multicast="auto")).multicast == "on"
    with pytest.raises(ViewerError, match="needs multicast"):
        observer_config(ClientConfig(multicast="off"))


# ------------------------------------------------------------------ scene and feed


def test_kinded_entities_keep_the_newest_kind_of_each_key() -> None:
    table = KindedEntities()
    batch = EntityStateBatch.zeros(3)
    batch.entity_id[:] = [(1, 1, 9), (1, 1, 4), (1, 1, 9)]
    batch.entity_type[:, 0] = [1, 3, 9]  # entity 9 reported twice: the later report wins
    table.apply_states(0.0, batch)
    keys = [entity_key((1, 1, n)) for n in (4, 9, 5)]
    assert table.kinds_of(keys).tolist() == [3, 9, 0]
    assert len(table) == 2  # the motion table took the states as usual
    again = EntityStateBatch.zeros(1)
    again.entity_id[:] = [(1, 1, 4)]
    again.entity_type[:, 0] = [1]
    table.apply_states(0.1, again)
    assert table.kinds_of(keys).tolist() == [1, 9, 0]


def _default_local():
    return match_world(file_hash(load_default_world().source))


def test_scene_shapes_from_the_world_file_and_the_servers_names() -> None:
    local = _default_local()
    scene = WorldScene(local, 25.0)
    bodies = local.loaded.bodies
    crate = scene.entry(entity_key((1, 1, bodies["crate-00"] + 1)), b"crate-00", -1, 1)
    assert crate.category == "crate" and crate.shape == {"type": "box",
                                                         "half_extents": [0.25, 0.25, 0.25]}
    assert scene.entry(entity_key((1, 1, bodies["ball-00"] + 1)), b"", -1, 1).category == "ball"
    ground = scene.entry(entity_key((1, 1, bodies["ground"] + 1)), b"", -1, CULTURAL)
    assert ground.category == "ground"
    ramp = scene.entry(entity_key((1, 1, bodies["ramp"] + 1)), b"ramp", -1, CULTURAL)
    assert ramp.category == "static" and ramp.shape["type"] == "mesh"
    beyond = entity_key((1, 1, 500))
    assert scene.entry(beyond, b"ann", -1, 3).shape["type"] == "capsule"
    assert scene.entry(beyond, b"ann-hand2", -1, 3).category == "hand"
    assert scene.entry(beyond, b"tracke-hand", -1, 3).category == "hand"  # digit cut off
    assert scene.entry(beyond, b"tool", -1, 1).category == "tool"
    # a world the viewer was not given: small boxes of their kind, never avatars
    blind = WorldScene(None, 25.0)
    assert blind.entry(entity_key((1, 1, 5)), b"crate-00", -1, 1).category == "dynamic"
    assert blind.entry(entity_key((1, 1, 3)), b"wall", -1, CULTURAL).category == "static"
    # kind 9 is Sensor/Emitter (SISO-REF-010 UID 7), no static geometry
    assert blind.entry(entity_key((1, 1, 3)), b"wall", -1, 9).category == "dynamic"
    assert blind.entry(entity_key((1, 1, 70)), b"ann", -1, 3).category == "avatar"
    described = scene.description()
    assert [r["name"] for r in described["rooms"]] == ["yard", "hall", "kitchen", "study"]
    mesh = described["meshes"][ramp.shape["mesh"]]
    assert len(mesh["faces"]) % 3 == 0 and max(mesh["faces"]) < len(mesh["vertices"]) // 3
    json.dumps(described)  # JSON-ready as it is


def test_camera_groups_hold_rooms_and_grid_cells_with_hysteresis() -> None:
    local = _default_local()
    base = CellMembership(PLAN, 30.0, building=local.building)
    base.update((2.0, -6.0, 0.0))  # in the yard: the avatar-style membership has rooms only
    view = ViewMembership(base, local.building)
    change = view.update((2.0, -6.0, 0.0))
    joined = set(change.subscribed)
    grid = {g for g in joined if g < 256}
    rooms = {g - 256 for g in joined if g >= 256}
    assert rooms == {0, 1, 2, 3}  # all four rooms reach into 30 m, seen from above
    cells = view.cells((2.0, -6.0, 0.0))
    assert grid == set(base.config.grid_pool.group_of_cells(cells).tolist())
    assert len(cells) == 25  # radius 2 cells: the 5 x 5 block
    assert not set(base.subscribed().tolist()) - joined or change.leaves
    # a step of one cell east keeps the western column (hysteresis)
    step = view.update((26.0, -6.0, 0.0))
    assert not step.leaves and set(step.subscribed) >= joined
    far = view.update((400.0, -6.0, 0.0))
    assert far.leaves and not {g for g in far.subscribed if g >= 256}


def _client_with_world() -> Client:
    client = Client(ClientConfig(), clock=lambda: 100.0)
    local = _default_local()
    client.world = local
    client.session.welcome = WelcomePdu(
        nonce=1, session_token=b"t" * 16, site=2, application=1, avatar=None, group_plan=PLAN,
        world_hash=file_hash(local.loaded.source), world_url="tcp://127.0.0.1:3002",
        simulation_time=0.0, heartbeat_interval=1.0, timeout=12.0)
    return client


def _states(ids: list[int], positions: list[tuple[float, float, float]],
            markings: list[bytes]) -> EntityStateBatch:
    batch = EntityStateBatch.zeros(len(ids))
    batch.entity_id[:] = [(1, 1, i) for i in ids]
    batch.location[:] = positions
    batch.marking[:] = markings
    batch.entity_type[:, 0] = 1  # crates and tools alike are platforms
    batch.dr_algorithm[:] = 1  # static: the table shows exactly the reported positions
    return batch


def test_feed_frames_follow_the_roster_and_show_collisions_and_tool_contacts() -> None:
    client = _client_with_world()
    crate = client.world.loaded.bodies["crate-09"] + 1
    tool = 300
    feed = ViewerFeed(client)
    client.remote.apply_states(100.0, _states([crate, tool], [(8.0, 2.0, 0.25),
                                                              (8.0, 2.0, 0.55)],
                                              [b"crate-09", b"tool"]))
    item = feed.build(100.0)
    roster = json.loads(item.roster.text)
    assert [e["category"] for e in roster["entities"]] == ["crate", "tool"]
    frame = decode_frame(item.frame)
    assert frame.roster == roster["version"] == item.roster.version
    np.testing.assert_allclose(frame.blocks["pos "], [[8.0, 2.0, 0.25], [8.0, 2.0, 0.55]])
    assert frame.blocks["stat"][0, 0] == 2 and frame.blocks["hits"].shape == (0, 5)
    np.testing.assert_allclose(frame.blocks["tool"], [[1, 0, 0, 1, 0.05]], atol=1e-6)
    # the tool presses on the crate: an arrow pushing it up, and a flash where they met
    feed.on_pdu(CollisionPdu(issuing_entity_id=EntityId(1, 1, tool),
                             colliding_entity_id=EntityId(1, 1, crate),
                             event_id=EventId(1, 1, 1), collision_type=1,
                             velocity=Vector3Float(0.0, 0.0, 0.4), mass=0.5,
                             location=Vector3Float(0.0, 0.0, -0.05)))
    again = feed.build(100.1)
    assert again.roster.version == item.roster.version  # nothing new: no roster re-sent
    blocks = decode_frame(again.frame).blocks
    np.testing.assert_allclose(blocks["hits"][0, :3], [8.0, 2.0, 0.5], atol=1e-6)
    np.testing.assert_allclose(blocks["hits"][0, 4], 0.2, rtol=1e-6)
    np.testing.assert_allclose(blocks["tool"], [[1, 0, 0, 1, 0.05]], atol=1e-6)
    # the tool lifts off: the contact ends; the flash fades out with time
    client.remote.apply_states(100.2, _states([tool], [(8.0, 2.0, 0.9)], [b"tool"]))
    later = decode_frame(feed.build(100.5).frame).blocks  # once the blend is over
    assert later["tool"].shape == (0, 5) and later["hits"].shape == (1, 5)
    assert decode_frame(feed.build(101.0).frame).blocks["hits"].shape == (0, 5)
    client.remote.remove([entity_key((1, 1, tool))])
    assert json.loads(feed.build(101.1).roster.text)["version"] == item.roster.version + 1


# ------------------------------------------------------------------ end to end


class DevTools:
    """A minimal Chrome DevTools protocol client over aiohttp's WebSocket."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.next_id = 0

    async def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        await self.ws.send_json({"id": self.next_id, "method": method, "params": params})
        while True:
            message = await self.ws.receive(30.0)
            if message.type != WSMsgType.TEXT:
                raise RuntimeError(f"DevTools socket: {message.type}")
            answer = json.loads(message.data)
            if answer.get("id") == self.next_id:
                if "error" in answer:
                    raise RuntimeError(f"{method}: {answer['error']}")
                return answer["result"]

    async def evaluate(self, expression: str) -> Any:
        result = await self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")


async def _until(what: str, check, timeout: float, every: float = 0.25):
    deadline = time.monotonic() + timeout
    while True:
        value = await check()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        await asyncio.sleep(every)


def _status(netns: NetNamespace) -> dict[str, float]:
    result = netns.run([sys.executable, "-m", "dve", "status", "--json"], timeout=10)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def _canvas_statistics(png: bytes, width: int) -> tuple[float, int]:
    """Luminance spread and distinct colours of the 3D view (the panel is cut off)."""
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), np.float64)
    view = image[:, : width - 320]
    luminance = view @ np.array([0.299, 0.587, 0.114])
    colours = np.unique(view.reshape(-1, 3).astype(np.uint8), axis=0)
    return float(luminance.std()), len(colours)


@contextlib.contextmanager
def _processes(log_dir: Path):
    """Started commands, each logging to its own file; all stopped (by id) at the end."""
    started: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(netns: NetNamespace, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = (log_dir / f"{name}.log").open("ab")
        process = netns.popen(argv, stdout=log, stderr=subprocess.STDOUT,
                              start_new_session=True)
        started.append((name, process))
        return process

    try:
        yield start
    finally:
        for _, process in reversed(started):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGTERM)
        for _, process in reversed(started):
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(5)


DVE = [sys.executable, "-m", "dve"]
WIDTH, HEIGHT = 1280, 760
needs_chromium = pytest.mark.skipif(CHROMIUM is None,
                                    reason="the browser tests need Chromium (`chromium`)")


def _chromium(tmp_path: Path) -> list[str]:
    return [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader", "--no-first-run", "--remote-debugging-port=9222",
            f"--user-data-dir={tmp_path / 'chromium'}", f"--window-size={WIDTH},{HEIGHT}",
            "about:blank"]


@contextlib.asynccontextmanager
async def _page(http: ClientSession):
    """The browser's tab, once Chromium and the viewer both answer, showing the viewer."""
    async def devtools_up():
        with contextlib.suppress(OSError):
            async with http.get("http://127.0.0.1:9222/json/list") as answer:
                pages = [t for t in await answer.json() if t["type"] == "page"]
                return pages[0]["webSocketDebuggerUrl"] if pages else None

    async def viewer_up():
        with contextlib.suppress(OSError):
            async with http.get("http://127.0.0.1:8080/") as answer:
                return answer.status == 200

    target = await _until("Chromium's DevTools", devtools_up, 40.0)
    await _until("the viewer's page", viewer_up, 40.0)
    async with http.ws_connect(target, max_msg_size=0) as ws:
        page = DevTools(ws)
        await page.call("Page.navigate", url="http://127.0.0.1:8080/")
        yield page


@needs_chromium
async def test_page_shows_what_the_server_has(netns: NetNamespace, tmp_path: Path) -> None:
    with _processes(tmp_path) as start:
        start(netns, "server", [*DVE, "server", "--metrics-port", "0"])
        for name in ("ann", "bob"):
            start(netns, name, [*DVE, "client", "--name", name, "--bot", "wander", "--quiet",
                                "--join-timeout", "40"])
        start(netns, "view", [*DVE, "view", "--http-port", "8080", "--view-radius", "150",
                              "--join-timeout", "40"])
        start(netns, "chromium", _chromium(tmp_path))
        reference = Client(ClientConfig(join_timeout=40.0, snapshot_timeout=20.0,
                                        view_radius=150.0, name="reference"))
        async with ClientSession() as http:
            await reference.start()
            try:
                reference.set_focus((12.0, -1.0, 0.0))
                # the camera's groups, like the viewer's: rooms and grid cells alike
                reference.membership = ViewMembership(reference.membership,
                                                      reference.world.building)
                async with _page(http) as page:
                    server = await asyncio.to_thread(_status, netns)
                    assert server["clients"] >= 3  # ann, bob and the viewer

                    async def all_there():
                        count = await page.evaluate(
                            "window.dveViewer ? dveViewer.entityCount : -1")
                        server = await asyncio.to_thread(_status, netns)
                        return count == server["entities"] and count

                    shown = await _until("the page's entity count to match the server's",
                                         all_there, 40.0, every=0.5)
                    dom = await page.evaluate(
                        "document.getElementById('entity-count').textContent")
                    await _until("the panel's count", lambda: page.evaluate(
                        f"document.getElementById('entity-count').textContent == '{shown}'"),
                        5.0)
                    assert shown >= 58, (shown, dom)  # 56 bodies of the world, 2 avatars
                    avatars = {}
                    for _ in range(3):
                        # the page's last frame, and the reference's view at that instant
                        # (both processes read the same monotonic clock)
                        at, positions = await page.evaluate(
                            "[dveViewer.time, dveViewer.entityPositions()]")
                        frame = reference.frame(at)
                        for ident, entity in positions.items():
                            if entity["marking"] not in ("ann", "bob"):
                                continue
                            row = frame.find(entity_key(map(int, ident.split(":"))))
                            assert row >= 0, ident
                            error = float(np.linalg.norm(np.array(entity["position"])
                                                         - frame.position[row]))
                            assert error < THRESHOLD, (entity["marking"], error)
                            avatars.setdefault(entity["marking"], []).append(entity["position"])
                        await asyncio.sleep(0.7)
                    assert sorted(avatars) == ["ann", "bob"]
                    moved = max(np.ptp(np.array(track), axis=0).max() for track in avatars.values())
                    assert moved > 0.05  # the page follows walking avatars, not a still image
                    shot = await page.call("Page.captureScreenshot", format="png")
                    png = base64.b64decode(shot["data"])
                    (tmp_path / "viewer.png").write_bytes(png)
                    spread, colours = _canvas_statistics(png, WIDTH)
                    assert spread > 8.0 and colours > 200, (spread, colours)
                    assert await page.evaluate("dveViewer.frames") > 3
            finally:
                await reference.close()
    logged = (tmp_path / "view.log").read_text()
    assert "Traceback" not in logged, logged[-3000:]
    assert "viewer at http://127.0.0.1:8080/" in logged
    assert "final " in logged  # SIGTERM ends the viewer cleanly, with its summary


def _avatars_and_ids(positions: dict[str, dict[str, Any]]) -> tuple[set[str], set[str]]:
    return ({e["marking"] for e in positions.values() if e["category"] == "avatar"},
            set(positions))


@needs_chromium
async def test_replay_seeks_show_the_entities_of_that_time(netns: NetNamespace,
                                                           tmp_path: Path) -> None:
    from dve.client.remote import key_to_id
    from dve.client.sessions.replay_cli import ReplayOptions
    from dve.client.sessions.replay_schedule import Replayer

    recording = tmp_path / "session.dvr"
    with _processes(tmp_path) as start:
        start(netns, "server", [*DVE, "server", "--metrics-port", "0"])
        start(netns, "ann", [*DVE, "client", "--name", "ann", "--bot", "wander", "--quiet",
                             "--join-timeout", "40"])
        await _until("the server", lambda: asyncio.to_thread(
            lambda: netns.run([*DVE, "status"], timeout=10).returncode == 0), 40.0)
        recorder = start(netns, "record", [*DVE, "record", "-o", str(recording),
                                           "--duration", "10", "--join-timeout", "20"])
        # bob comes and goes while the recorder runs
        bob = start(netns, "bob", [*DVE, "client", "--name", "bob", "--bot", "wander",
                                   "--quiet", "--duration", "3", "--join-timeout", "20"])
        await asyncio.to_thread(recorder.wait, 40)
        await asyncio.to_thread(bob.wait, 20)
    assert recorder.returncode == 0, (tmp_path / "record.log").read_text()

    replay = Replayer(recording, ReplayOptions(serve=False))

    def expected(seconds: float) -> set[str]:
        keys = replay.state_at(round(seconds * 1e9)).entity_rows()[0]
        return {":".join(map(str, key_to_id(int(k)))) for k in keys}

    middle = replay.duration / 2
    # the nearest instant whose entity set differs from the middle's (bob gone, or not yet
    # there), a little after the change; not in the last second (a replay loops from there)
    steps = np.arange(0.25, replay.duration / 2 - 1.0, 0.25)
    other = next((t for offset in steps for t in (middle + offset, middle - offset)
                  if expected(t) != expected(middle) and expected(t + 0.25) == expected(t)),
                 None)
    assert other is not None, "bob never came or went during the recording"
    with _processes(tmp_path) as start:
        start(netns, "view", [*DVE, "view", "--http-port", "8080", "--replay",
                              str(recording)])
        start(netns, "chromium", _chromium(tmp_path))
        async with ClientSession() as http, _page(http) as page:
            state = await _until("the replay's controls", lambda: page.evaluate(
                "window.dveViewer && dveViewer.replay"), 40.0)
            assert abs(state["duration"] - replay.duration) < 0.05
            await page.evaluate("dveViewer.pause()")
            seen = []
            for seconds in (middle, other, middle):
                await page.evaluate(f"dveViewer.seek({seconds})")

                async def there(seconds=seconds):
                    shown = await page.evaluate("[dveViewer.replay, dveViewer.entityPositions()]")
                    at, positions = shown
                    return (abs(at["position"] - seconds) < 0.05 and at["paused"]
                            and _avatars_and_ids(positions)[1] == expected(seconds)
                            and positions)

                positions = await _until(f"the entities at {seconds:.2f} s", there, 20.0)
                seen.append(_avatars_and_ids(positions)[0])
            assert seen[0] == seen[2] and len(seen[0] ^ seen[1]) == 1  # bob, at one time only
            controls = await page.evaluate(
                "[document.getElementById('replay').hidden, "
                "document.getElementById('play-pause').textContent]")
            assert controls == [False, "play"]
            await page.evaluate("dveViewer.setSpeed(2); dveViewer.resume()")
            await _until("the replay to play on at 2x", lambda: page.evaluate(
                "!dveViewer.replay.paused && dveViewer.replay.speed == 2"), 10.0)
    logged = (tmp_path / "view.log").read_text()
    assert "Traceback" not in logged, logged[-3000:]
    assert "replay of" in logged


@needs_chromium
async def test_a_tracked_avatar_nods_on_the_page_while_its_body_stands(
        netns: NetNamespace, tmp_path: Path) -> None:
    import socket

    from dve.sim import quat
    from dve.sim.orientation import quat_to_euler

    yaw, pitch, roll = 0.6, 0.5, -0.2
    z, y, x = np.eye(3)[::-1]
    pose = quat.multiply(quat.from_axis_angle(z, yaw), quat.multiply(
        quat.from_axis_angle(y, pitch), quat.from_axis_angle(x, roll)))
    line = ("T 0 2.0 -6.0 1.7 " + " ".join(f"{v:.6f}" for v in pose)).encode()
    with _processes(tmp_path) as start:
        start(netns, "server", [*DVE, "server", "--metrics-port", "0"])
        start(netns, "nod", [*DVE, "tracker", "--source", "udp", "9555", "--sensors", "1",
                             "--name", "nod", "--quiet", "--join-timeout", "40"])
        start(netns, "view", [*DVE, "view", "--http-port", "8080", "--view-radius", "150",
                              "--join-timeout", "40"])
        start(netns, "chromium", _chromium(tmp_path))
        device = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        async def bridge():  # the head tracker's device bridge, reporting at 50 Hz
            while True:
                device.sendto(line, ("127.0.0.1", 9555))
                await asyncio.sleep(0.02)

        async def head_of_nod():
            positions = await page.evaluate("window.dveViewer ? dveViewer.entityPositions() : {}")
            shown = [e for e in positions.values() if e["marking"] == "nod" and "head" in e]
            if not shown:
                return None
            angles = quat_to_euler(np.array(shown[0]["head"]))
            return shown[0] if abs(angles[1] - pitch) < 0.02 else None

        reporting = asyncio.create_task(bridge())
        try:
            async with ClientSession() as http, _page(http) as page:
                nod = await _until("the tracked avatar's head to pitch on the page",
                                   head_of_nod, 60.0)
        finally:
            reporting.cancel()
            device.close()
    np.testing.assert_allclose(nod["up"], (0.0, 0.0, 1.0), atol=1e-3)  # the body stands
    _, theta, phi = quat_to_euler(np.array(nod["head"]))
    assert abs(theta - pitch) < 0.02 and abs(phi - roll) < 0.02, (theta, phi)
