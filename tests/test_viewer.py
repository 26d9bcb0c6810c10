"""The web viewer (``fusepose view``): its frames, its newest-wins outboxes, and
end to end against the replay → tracker stack over zenoh, with a websockets
client and with Debian's Chromium (headless, driven by Playwright)."""
from __future__ import annotations

import asyncio
import json
import re
import socket
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from websockets.sync.client import connect

from clients.viewer import frames
from clients.viewer.server import Broadcaster, Counters
from common.net.transport import free_port
from common.skeleton import JOINTS, PARENTS
from common.wire import schema
from services import cli
from stack import HANG_BOUND_S, TRACKER, wait_until

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = {"width": 1280, "height": 760}


# --- frames -------------------------------------------------------------------------

def test_every_joint_belongs_to_its_limb_or_the_body():
    parts = dict(zip(JOINTS, frames.joint_parts(tuple(JOINTS), tuple(int(p) for p in PARENTS))))
    assert parts["LeftArm"] == parts["LeftForeArm"] == parts["LeftHand"] == "larm"
    assert parts["RightHand"] == "rarm" and parts["LeftToeBase"] == "lleg"
    assert parts["RightUpLeg"] == parts["RightFoot"] == "rleg"
    assert parts["Hips"] == parts["LeftShoulder"] == parts["Head"] == "body"


@pytest.mark.parametrize("scale, units_per_mm", [(0.001, 1), (0.0001, 10)])
def test_a_depth_frame_is_subsampled_to_millimetres_with_its_intrinsics(scale, units_per_mm):
    rng = np.random.default_rng(1)
    mm = rng.integers(500, 4500, size=(240, 320))
    mm[rng.random(mm.shape) < 0.1] = 0
    frame = schema.DepthFrame.from_image((mm * units_per_mm).astype(np.uint16), sensor="k",
                                         seq=7, t=1.5, fx=285.0, fy=286.0, cx=159.5,
                                         cy=119.5, scale=scale)
    data = frames.depth_frame(frame)
    header, pixels = frames.parse_depth_frame(data)
    assert (len(data) - pixels.nbytes) % 2 == 0             # pixels at an even offset
    np.testing.assert_array_equal(pixels, mm[::2, ::2])
    assert (header["width"], header["height"], header["seq"]) == (160, 120, 7)
    assert (header["fx"], header["cx"], header["cy"]) == (142.5, 79.75, 59.75)
    measured = mm[::2, ::2][mm[::2, ::2] > 0]
    assert header["near"] == pytest.approx(np.percentile(measured, 2) / 1e3, abs=1e-3)
    assert 0.5 < header["near"] < header["far"] < 4.5


def test_recent_latency_is_the_median_of_the_last_second():
    now = [100.0]
    window = frames.RecentLatency(window_s=1.0, clock=lambda: now[0])
    assert window.p50_ms() is None
    for t, lat in [(98.5, 0.5), (99.2, 0.010), (99.5, 0.020), (99.9, 0.030)]:
        window.add(t, lat)
    assert window.p50_ms() == pytest.approx(20.0)        # the 0.5 s one left the window
    now[0] = 102.0
    assert window.p50_ms() is None


# --- newest wins per browser ---------------------------------------------------------

class FakeBrowser:
    """A connection whose ``send`` waits while ``stalled``; it closes on ``close()``."""

    def __init__(self, stalled: bool = False):
        self.got: list = []
        self.remote_address = ("fake", 0)
        self.flowing, self.closed = asyncio.Event(), asyncio.Event()
        if not stalled:
            self.flowing.set()

    async def send(self, frame) -> None:
        await self.flowing.wait()
        self.got.append(frame)

    def __aiter__(self):
        return self

    async def __anext__(self):
        await self.closed.wait()
        raise StopAsyncIteration


def test_a_stalled_browser_gets_only_the_newest_and_holds_up_nobody():
    async def scenario():
        counters = Counters()
        hub = Broadcaster("hello", counters)
        fast, stalled = FakeBrowser(), FakeBrowser(stalled=True)
        handlers = [asyncio.create_task(hub.handle(b)) for b in (fast, stalled)]
        await asyncio.sleep(0.01)
        for seq in range(50):
            hub.offer("pose", f"pose {seq}")
            if seq % 10 == 0:
                hub.offer("depth", f"depth {seq}".encode())
            await asyncio.sleep(0.001)
        fast_got = list(fast.got)
        stalled.flowing.set()
        await asyncio.sleep(0.01)
        during = counters.snapshot()
        for b in (fast, stalled):
            b.closed.set()
        await asyncio.gather(*handlers)
        return fast_got, stalled.got, during, counters.snapshot()

    fast_got, stalled_got, during, after = asyncio.run(scenario())
    assert fast_got[0] == "hello" and [f for f in fast_got if isinstance(f, str)][1:] == \
        [f"pose {s}" for s in range(50)]
    assert stalled_got == ["hello", "pose 49", b"depth 40"]
    assert during["browsers"] == 2 and during["replaced"] == 49 + 4 and after["browsers"] == 0


# --- the command's options ------------------------------------------------------------

def test_bad_options_exit_2_with_one_line(capsys):
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        cases = {("--port", "70000"): "--port 70000 is outside 0..65535",
                 ("--port", str(port)): f"127.0.0.1:{port}: Address already in use",
                 ("--depth-rate", "40"): "--depth-rate 40 is outside 0..15 Hz",
                 ("--tracker", "a/b"): "--tracker 'a/b' must be one key chunk",
                 ("--connect", "localhost"): "bad endpoint 'localhost'"}
        for argv, message in cases.items():
            assert cli.main(["view", *argv]) == 2
            err = capsys.readouterr().err
            assert err.startswith("fusepose view: ") and message in err and err.count("\n") == 1


# --- end to end: the viewer against the replay stack -----------------------------------

def _http(url: str) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return r.status, r.headers["Content-Type"], r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers["Content-Type"], exc.read()


def _start_viewer(stack, port: int) -> str:
    stack.procs.start("viewer", "view", "--port", str(port))
    url = f"http://127.0.0.1:{port}/"

    def up():
        try:
            return _http(url)[0] == 200
        except OSError:
            return False

    assert wait_until(up), stack.procs.logs_text()
    return url


@pytest.fixture(scope="module")
def viewer(replay_stack):
    """``fusepose view`` on a free port: its URL."""
    port = free_port()
    url = _start_viewer(replay_stack, port)
    yield url
    if "viewer" in replay_stack.procs.procs:
        replay_stack.procs.stop("viewer")


def test_the_server_serves_the_page_and_nothing_else(viewer):
    status, ctype, body = _http(viewer)
    assert status == 200 and ctype.startswith("text/html") and b'src="viewer.js"' in body
    assert b"://" not in body                                   # nothing from elsewhere
    status, ctype, body = _http(viewer + "viewer.js")
    assert status == 200 and "javascript" in ctype and b"fuseposeViewer" in body
    assert set(re.findall(rb"\w+://", body)) == {b"ws://", b"wss://"}
    assert _http(viewer + "viewer.css")[:2] == (200, "text/css; charset=utf-8")
    assert _http(viewer + "secrets.txt")[0] == 404


def test_a_websocket_client_gets_hello_poses_depth_and_status(viewer):
    got: dict[str, list] = {"hello": [], "pose": [], "depth": [], "status": []}
    with connect(viewer.replace("http", "ws") + "ws", open_timeout=HANG_BOUND_S) as ws:
        while len(got["pose"]) < 10 or not got["depth"] or not got["status"]:
            frame = ws.recv(timeout=HANG_BOUND_S)
            if isinstance(frame, bytes):
                got["depth"].append(frames.parse_depth_frame(frame))
            else:
                msg = json.loads(frame)
                got[msg["type"]].append(msg)
    hello = got["hello"][0]
    assert hello["viewer"] == "viewer" and hello["tracker"] == "*"
    assert hello["parts"] == list(schema.BODY_PARTS)
    seqs = [p["seq"] for p in got["pose"]]
    assert seqs == sorted(set(seqs))
    pose = got["pose"][-1]
    assert pose["tracker"] == TRACKER and pose["joints"] == list(JOINTS)
    assert pose["parents"] == [int(p) for p in PARENTS] and len(pose["parts"]) == len(JOINTS)
    positions = np.array(pose["positions"])
    assert positions.shape == (len(JOINTS), 3) and 1.0 < positions[0, 2] < 5.0
    assert pose["state"] in schema.STATES and pose["lookup"] in schema.LOOKUPS
    assert set(pose["visibility"]) <= set(schema.BODY_PARTS)
    assert 0 < pose["latency_ms"] < 1000 and pose["rate_hz"] > 0 and pose["latency_p50_ms"] > 0
    header, pixels = got["depth"][-1]
    assert header["width"] <= 160 and header["height"] <= 120 and header["sensor"]
    assert pixels.shape == (header["height"], header["width"]) and (pixels > 0).mean() > 0.5
    assert got["status"][-1]["rate_hz"] > 0 and got["status"][-1]["browsers"] >= 1


def test_the_viewer_is_a_service_with_figures(viewer, replay_stack):
    with replay_stack.client() as client:
        info = wait_until(lambda: client.info("viewer"))
    assert info["kind"] == "viewer" and info["config"]["http"] == viewer
    assert info["stats"]["pose_rate_hz"] > 0 and set(info["stats"]["sent"]) >= {"pose", "depth"}


# --- end to end in Chromium ------------------------------------------------------------

@pytest.fixture(scope="module")
def page(viewer):
    """The viewer in headless Chromium; ``page.console_errors`` collects errors."""
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} is missing (Debian's chromium package; make test installs it)")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport=VIEWPORT)
        page.console_errors = []
        page.on("console", lambda m: m.type == "error" and page.console_errors.append(m.text))
        page.on("pageerror", lambda e: page.console_errors.append(str(e)))
        page.goto(viewer)
        yield page
        browser.close()


def _state(page, expression: str):
    return page.evaluate(f"(v => {expression})(window.fuseposeViewer)")


def _wait(page, condition: str) -> None:
    """Until ``condition`` holds on the page; polled from here, since a polling
    wait_for_function evaluates strings, which the page's CSP forbids."""
    assert wait_until(lambda: _state(page, condition), step=0.05), condition


SKELETON_PIXELS = """() => {
    // pixels of the 3D canvas within a small distance of a body part's colour
    const c = document.getElementById("scene");
    const data = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
    const colours = Object.values(window.fuseposeViewer.partColours);
    let n = 0;
    for (let i = 0; i < data.length; i += 4) {
        if (colours.some(([r, g, b]) => Math.abs(data[i] - r) + Math.abs(data[i + 1] - g)
                                        + Math.abs(data[i + 2] - b) < 40)) n++;
    }
    return n;
}"""


def test_the_page_loads_and_draws_the_skeleton(page):
    _wait(page, "v.connected && v.posesDrawn > 0")
    assert page.locator("#connection").inner_text() == "connected"
    assert _state(page, "v.tracker") == TRACKER
    assert page.evaluate(SKELETON_PIXELS) > 500
    joints = _state(page, "v.screenJoints")
    assert len(joints) == len(JOINTS)
    inside = [0 <= x <= VIEWPORT["width"] and 0 <= y <= VIEWPORT["height"]
              for x, y in filter(None, joints)]
    assert len(inside) == len(JOINTS) and all(inside)
    assert page.console_errors == [] and _state(page, "v.errors") == []


def test_the_skeleton_updates_as_poses_arrive(page):
    _wait(page, "v.posesDrawn > 0")
    seq, drawn = _state(page, "[v.lastSeq, v.posesDrawn]")
    canvas = page.locator("#scene")
    before = canvas.screenshot()
    _wait(page, f"v.lastSeq > {seq + 10} && v.posesDrawn > {drawn + 10}")
    assert canvas.screenshot() != before


def test_the_depth_image_and_the_panel_show(page):
    _wait(page, "v.depthFrames > 0 && v.depthDrawn > 0 && v.rateHz > 0")
    colours = page.evaluate("""() => {
        const c = document.getElementById("depth");
        const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
        const seen = new Set();
        for (let i = 0; i < d.length; i += 4) seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
        return seen.size;
    }""")
    assert colours > 50                                     # a false-colour image, not a fill
    assert page.locator("#state").inner_text().replace(" ", "_") in schema.STATES
    assert page.locator("#lookup").inner_text() in schema.LOOKUPS
    assert re.fullmatch(r"\d+\.\d Hz", page.locator("#rate").inner_text())
    assert re.fullmatch(r"\d+\.\d ms", page.locator("#latency").inner_text())
    widths = [page.locator(f"#vis-{p} .fill").evaluate("e => e.style.width")
              for p in schema.BODY_PARTS]
    assert any(w not in ("", "0", "0%") for w in widths)
    assert "160×120" in page.locator("#depth-info").inner_text()


def test_dragging_orbits_and_the_wheel_zooms(page):
    _wait(page, "v.posesDrawn > 0")
    probe = "(t => v.project([t[0] + 1, t[1], t[2]]).concat(v.project(t)))(v.target)"
    yaw = _state(page, "v.view.yaw")
    x1, y1, cx, cy = _state(page, probe)
    box = page.locator("#scene").bounding_box()
    page.mouse.move(box["x"] + 400, box["y"] + 300)
    page.mouse.down()
    page.mouse.move(box["x"] + 650, box["y"] + 300, steps=10)
    page.mouse.up()
    assert _state(page, "v.view.yaw") == pytest.approx(yaw - 0.008 * 250)
    x2, y2, cx2, cy2 = _state(page, probe)
    # a metre to the side of the target, seen from 90° further round, moves on screen
    assert abs((x2 - cx2) - (x1 - cx)) > 100
    distance = _state(page, "v.view.distance")
    page.mouse.wheel(0, -300)
    _wait(page, f"v.view.distance < {distance}")
    page.dblclick("#scene")
    _wait(page, "v.view.yaw === 0.5")


def test_the_page_reconnects_when_the_viewer_restarts(page, viewer, replay_stack):
    _wait(page, "v.connected")
    assert replay_stack.procs.stop("viewer") == 0           # SIGTERM: a clean stop
    _wait(page, "!v.connected")
    assert "disconnected" in page.locator("#connection").get_attribute("class")
    seq = _state(page, "v.lastSeq")
    _start_viewer(replay_stack, int(viewer.rsplit(":", 1)[1].strip("/")))
    _wait(page, f"v.connected && v.lastSeq > {seq}")
