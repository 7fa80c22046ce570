"""What a first look at the browser viewer shows (issue #16): a head-tracked avatar stands
upright although its head is pitched and rolled, the entity list gives the world file's full
names (a hover shows them too), the header names the world once, and the default camera
frames the world's bounds. A real server, a tracker fed a pitched head over UDP and
``dve view``, with headless Chromium, in a private network namespace."""

from __future__ import annotations

import socket
from pathlib import Path

import numpy as np
from aiohttp import ClientSession
from test_viewer import DVE, _chromium, _page, _processes, _until, needs_chromium

from dve.sim import quat

from netns import NetNamespace

TRACKER_PORT = 47011
X, Y, Z = np.eye(3)
#: A head turned 0.6 rad, nodding 1.0 rad down and tilted 0.4 rad.
HEAD = quat.multiply(quat.from_axis_angle(Z, 0.6), quat.multiply(
    quat.from_axis_angle(Y, 1.0), quat.from_axis_angle(X, 0.4)))
LINE = ("T 0 2.0 -6.0 1.7 " + " ".join(f"{v:.6f}" for v in HEAD) + "\n").encode()


@needs_chromium
async def test_the_page_stands_a_tracked_avatar_up_and_names_bodies_in_full(
        netns: NetNamespace, tmp_path: Path) -> None:
    feed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with feed, _processes(tmp_path) as start:
        start(netns, "server", [*DVE, "server", "--metrics-port", "0"])
        start(netns, "tracker", [*DVE, "tracker", "--source", "udp", str(TRACKER_PORT),
                                 "--sensors", "1", "--name", "walker", "--join-timeout", "40"])
        start(netns, "view", [*DVE, "view", "--http-port", "8080", "--view-radius", "150",
                              "--join-timeout", "40"])
        start(netns, "chromium", _chromium(tmp_path))
        async with ClientSession() as http, _page(http) as page:

            async def walker():
                feed.sendto(LINE, ("127.0.0.1", TRACKER_PORT))
                poses = await page.evaluate(
                    "window.dveViewer ? dveViewer.entityPositions() : {}")
                found = [e for e in poses.values()
                         if e["marking"] == "walker" and e["category"] == "avatar"]
                return found[0] if found and abs(found[0]["position"][2] - 1.7) < 0.3 else None

            avatar = await _until("the tracked avatar near its head's position", walker,
                                  60.0, every=0.1)

            async def nodding():
                """The avatar once its head shows the nod (the server sends the head's
                pitch and roll as Articulated Parts; the tracker's filter converges)."""
                found = await walker()
                looks = quat.rotate(np.array(found["head"]), X) if found else np.zeros(3)
                return found if looks[2] < -0.8 else None  # pitched 1 rad: looks down

            avatar = await _until("the pitched head on the page", nodding, 30.0, every=0.05)
            assert float(np.dot(avatar["up"], Z)) > 0.999, avatar  # the body stands

            # a pose sent from elsewhere (another source, an older recording): the body
            # keeps its heading and stands, the head takes the nod and the tilt
            split = await page.evaluate(f"dveViewer.splitAvatarPose({HEAD.tolist()})")
            body, nod = np.array(split["body"]), np.array(split["head"])
            np.testing.assert_allclose(quat.rotate(body, Z), Z, atol=1e-6)
            forward = quat.rotate(body, X)
            assert np.isclose(np.arctan2(forward[1], forward[0]), 0.6, atol=1e-6)
            assert abs(float(np.dot(quat.multiply(body, nod), HEAD))) > 1 - 1e-9
            assert quat.rotate(nod, X)[2] < -0.8  # the head looks down (pitched 1 rad)

            names = await page.evaluate(
                "[...document.querySelectorAll('#entity-list li')].map("
                "li => [li.querySelector('.name').textContent, li.title])")
            shown = {name for name, _ in names}
            assert {"wall-kitchen-study-lintel", "wall-south-a", "wall-south-b"} <= shown
            assert not any(name.endswith("-") and len(name) == 11 for name in shown)
            title = dict(names)["wall-kitchen-study-lintel"]
            assert title.startswith("wall-kitchen-study-lintel (")
            header = await page.evaluate("document.getElementById('world-name').textContent")
            assert header == "world default matches the server's"
            assert await page.evaluate("dveViewer.boundsInView()")
