"""The live views with real parts: two `coplanar peer --tracker groundtruth` processes on rendered rooms,
`coplanar view` (web page and Foxglove server) and `coplanar record` on loopback Zenoh, a real headless
Chromium, a foxglove.sdk.v1 WebSocket client, hostile messages from a third session, and a replay of the
recording into a second dashboard.

Peer `a` serves its AR view (--view) and `b` publishes previews (--preview); `b` stops first, so the
dashboard must show it lost while `a` goes on.
"""

from __future__ import annotations

import asyncio
import json
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import aiohttp
import cv2
import jsonschema
import numpy as np
import pytest
import zenoh

from coplanar.recorder.export import load_schema
from coplanar.shared.net import free_ports, make_config, wait_listening
from coplanar.shared.procs import wait_until
from coplanar.shared.sim import render_room, room_spec

ROOT = Path(__file__).resolve().parents[1]
# The table as the paper estimates it (plane, hull): these tests are about the network and the views,
# not the table's rectangle (issue 14's --table-frame edges, tested on its own), which gives no hull on
# these short rooms for many seconds.
TABLE = ("--table-frame", "paper")
ROOM = "viewtest"
FRAMES = 45
# (room, seconds, camera frames/s). a's AR view is streamed: its room is filmed at 2 frames/s, a rate
# its compositor sustains on the 2-core box even when the whole suite loads it (composing one 640x480
# frame costs 50-180 ms of CPU there, more than a's own frame, so at 5 frames/s under load the
# compositor fell behind the peer), so that the stream test below tests delivery; how fast the AR
# view can go is bench_view's question.
PEERS = {"a": ("room-a", 34.0, 2.0), "b": ("room-b", 24.0, 30.0)}
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")

pytestmark = pytest.mark.timeout(150)


def _state(port: int) -> dict:
    import urllib.request

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/state.json", timeout=5) as r:
        return json.loads(r.read())


def _peers(state: dict) -> dict[str, dict]:
    return {p["id"]: p for p in state.get("peers", [])}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("view")
    cache = ROOT / ".cache" / "coplanar" / "test-rooms"
    rooms = {}
    for peer, (name, _, fps) in PEERS.items():
        rooms[peer] = cache / (f"{name}-{FRAMES}" if fps == 30.0 else f"{name}-{FRAMES}-{fps:g}fps")
        render_room(room_spec(name, frames=FRAMES, fps=fps), rooms[peer])
    zport, rport, web, fox, ar, *ports = free_ports(5 + len(PEERS))
    common = ["--no-multicast", "--room", ROOM]
    view = subprocess.Popen([sys.executable, "-m", "coplanar",
                             "view", *common, "--port", str(web), "--foxglove", str(fox),
                             "--listen", f"tcp/127.0.0.1:{zport}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    rec = subprocess.Popen([sys.executable, "-m", "coplanar", "record", str(tmp / "room.mcap"), *common,
                            "--listen", f"tcp/127.0.0.1:{rport}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    procs = {}
    try:
        assert wait_listening(zport) and wait_listening(rport) and wait_listening(web)
        for i, (peer, (_, seconds, _fps)) in enumerate(PEERS.items()):
            cmd = [sys.executable, "-m", "coplanar", "peer", "--id", peer, "--source", str(rooms[peer]), *common,
                   "--tracker", "groundtruth", *TABLE, "--realtime", "--loop", "--duration", str(seconds),
                   "--listen", f"tcp/127.0.0.1:{ports[i]}"]
            for p in [zport, rport, *ports[:i]]:
                cmd += ["--connect", f"tcp/127.0.0.1:{p}"]
            cmd += ["--view", str(ar)] if peer == "a" else ["--preview", "4"]
            procs[peer] = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                           text=True)
        # Ready when the page's state has both peers tracking and both tables in the shared area.
        def ready():
            s = _state(web)
            ps = _peers(s)
            return (all(ps.get(p, {}).get("shown") == "ok" for p in PEERS) and s["shared_area"] is not None
                    and sorted(s["shared_area"]["members"]) == sorted(PEERS))

        assert wait_until(ready, 30.0, 0.2), f"the room never came together: {_state(web)}"
        yield {"tmp": tmp, "web": web, "fox": fox, "ar": ar, "zport": zport, "procs": procs, "view": view,
               "rec": rec, "recording": tmp / "room.mcap"}
    finally:
        for p in [*procs.values(), view, rec]:
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        for p in [*procs.values(), view, rec]:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.fail("Chromium and chromedriver are needed (apt-get install -y chromium chromium-driver; .ci/run "
                    "installs them)")
    import tempfile

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="coplanar-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
                 "--window-size=1400,1000", "--disable-dev-shm-usage"):
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(20)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def _js(driver, script: str):
    return driver.execute_script(script)


def test_the_dashboard_in_a_real_browser_shows_both_peers_the_shared_area_and_a_moving_avatar(room, browser, tmp_path):
    browser.get(f"http://127.0.0.1:{room['web']}/")

    def cards():
        return _js(browser, "return [...document.querySelectorAll('.card')]"
                            ".map(c => [c.dataset.peer, c.dataset.shown])")

    assert wait_until(lambda: sorted(cards()) == [["a", "ok"], ["b", "ok"]], 15.0, 0.2), cards()
    members = _js(browser, "return document.getElementById('area').dataset.members")
    assert sorted(members.split(",")) == ["a", "b"]
    assert "shared area" in browser.find_element("id", "area").text
    assert browser.find_element("id", "waiting").get_attribute("hidden") is not None

    def avatar(peer):
        return _js(browser, f"const e = document.querySelector('#avatars li[data-peer=\"{peer}\"]');"
                            "return e ? [+e.dataset.x, +e.dataset.z, +e.dataset.seq] : null")

    first = avatar("a")
    u0 = _js(browser, "return window.coplanarView.updates")
    time.sleep(2.0)
    second = avatar("a")
    u1 = _js(browser, "return window.coplanarView.updates")
    assert first and second and second[2] > first[2]
    assert np.hypot(second[0] - first[0], second[1] - first[1]) > 1e-3, (first, second)  # a moves round its table
    assert (u1 - u0) / 2.0 >= 10.0, f"the page updated at {(u1 - u0) / 2.0:.1f} Hz"
    card = browser.find_element("css selector", '.card[data-peer="a"]').text
    assert "fps" in card and "latency" in card and "metric" in card and "yes" in card
    assert "ok: metric and on its table" in card  # the Status' reason and detail
    # b publishes previews: its thumbnail is on the page.
    assert wait_until(lambda: _js(browser, "return window.coplanarView.previewCount") > 0, 5.0, 0.2)
    assert browser.find_element("css selector", '#previews figure[data-peer="b"] img').get_attribute("src")
    browser.save_screenshot(str(tmp_path / "dashboard.png"))
    assert (tmp_path / "dashboard.png").stat().st_size > 10_000
    assert _js(browser, "return coplanar.bad") == 0


def test_hostile_messages_are_counted_and_the_page_goes_on(room, browser):
    conf = make_config(connect=[f"tcp/127.0.0.1:{room['zport']}"], multicast=False)
    session = zenoh.open(conf)
    try:
        time.sleep(0.5)
        before = _peers(_state(room["web"]))["a"]["rejected_here"]
        bad = [b"\xc1", b"\x93\x01\x02", json.dumps({"v": 2}).encode(), b"\x00" * 5000]
        for payload in bad:
            session.put(f"coplanar/{ROOM}/peer/a/pose", payload)
            session.put(f"coplanar/{ROOM}/peer/a/preview", payload)
            session.put(f"coplanar/{ROOM}/peer/a/hull", payload)
            # One sender's waiting message on a key is replaced by its next one (counted as coalesced,
            # as in the peers' inbox): a pause lets the view take each one before the next arrives.
            time.sleep(0.1)
        session.put(f"coplanar/{ROOM}/peer/a/preview", b"\x00" * 70_000)  # over the size limit
        # A valid Preview whose bytes are no JPEG of the size it claims.
        from coplanar.shared.protocol import Preview
        session.put(f"coplanar/{ROOM}/peer/a/preview",
                    Preview(peer="a", seq=1, t=time.time(), w=64, h=48, img=b"\xff\xd8 no jpeg").encode())
        want = before + 3 * len(bad) + 2

        def counted():
            return _peers(_state(room["web"]))["a"]["rejected_here"] >= want

        assert wait_until(counted, 5.0, 0.1), _peers(_state(room["web"]))["a"]["rejected_here"]
    finally:
        session.close()
    u0 = _js(browser, "return window.coplanarView.updates")
    time.sleep(0.5)
    assert _js(browser, "return window.coplanarView.updates") > u0
    assert _js(browser, "return coplanar.bad") == 0
    assert "here" in browser.find_element("css selector", '.card[data-peer="a"]').text


async def _foxglove_scene(port: int, timeout: float) -> tuple[dict, dict]:
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(f"ws://127.0.0.1:{port}", protocols=("foxglove.sdk.v1",)) as ws:
            assert ws.protocol == "foxglove.sdk.v1"
            channels: dict[int, dict] = {}
            subscribed: dict[int, dict] = {}
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                msg = await ws.receive(timeout=deadline - time.monotonic())
                if msg.type == aiohttp.WSMsgType.TEXT:
                    op = json.loads(msg.data)
                    if op.get("op") == "advertise":
                        for ch in op["channels"]:
                            channels[ch["id"]] = ch
                        wanted = [c for c in channels.values() if c["topic"] == "/coplanar/avatars"
                                  and c["id"] not in [s["id"] for s in subscribed.values()]]
                        if wanted:
                            sub = {"id": len(subscribed) + 1, "channelId": wanted[0]["id"]}
                            subscribed[sub["id"]] = wanted[0]
                            await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [sub]}))
                elif msg.type == aiohttp.WSMsgType.BINARY:
                    data = msg.data
                    if data[0] != 0x01:
                        continue
                    sub_id, _log_ns = struct.unpack_from("<IQ", data, 1)
                    body = json.loads(data[13:])
                    ids = {e["id"] for e in body["entities"]}
                    if {"avatar/a", "avatar/b"} <= ids:
                        return subscribed[sub_id], body
                else:
                    break
            raise AssertionError(f"no SceneUpdate with both avatars; channels {list(channels.values())}")


def test_a_foxglove_client_gets_a_scene_update_with_every_peers_avatar(room):
    channel, body = asyncio.run(_foxglove_scene(room["fox"], 10.0))
    assert channel["encoding"] == "json" and channel["schemaName"] == "foxglove.SceneUpdate"
    jsonschema.Draft202012Validator(load_schema("SceneUpdate")).validate(body)
    avatar = next(e for e in body["entities"] if e["id"] == "avatar/a")
    assert avatar["frame_id"] == "a_camera" and avatar["frame_locked"] and avatar["lines"][0]["points"]


async def _ar_frames(port: int, seconds: float) -> list[tuple[float, float, bytes]]:
    """(receive time, the peer's hand-over time, JPEG) of every frame for `seconds`."""
    frames = []
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(f"ws://127.0.0.1:{port}/ws") as ws:
            start = time.monotonic()
            while time.monotonic() - start < seconds:
                msg = await ws.receive(timeout=seconds)
                if msg.type == aiohttp.WSMsgType.BINARY:
                    data = msg.data
                    n = data[1]
                    t, _seq = struct.unpack_from("<dI", data, 2 + n)
                    frames.append((time.time(), t, data[2 + n + 12:]))
    return frames


def test_the_peers_ar_stream_keeps_up_with_its_fps(room):
    """Frames arrive, decode, and their count over 3 s matches the peer's fps within 20 %."""
    from coplanar.shared.protocol import Pose, key_pose

    sent: list[float] = []  # the peer's own frame times: one Pose per frame it handled
    session = zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{room['zport']}"], multicast=False))
    sub = session.declare_subscriber(key_pose(ROOM, "a"), lambda s: sent.append(Pose.decode(s.payload.to_bytes()).t))
    try:
        frames = asyncio.run(_ar_frames(room["ar"], 6.0))
    finally:
        sub.undeclare()
        session.close()
    # A 3 s window on the peer's clock, after the peer has settled into handing frames to the view
    # (only while a page is open); frames are counted by the time the peer took their camera frame.
    t0 = frames[0][1] + 1.5
    t1 = t0 + 3.0
    window = [(recv, t, jpeg) for recv, t, jpeg in frames if t0 <= t < t1]
    rate = len(window) / 3.0
    fps = sum(t0 <= t < t1 for t in sent) / 3.0
    delays = np.array([(recv - t) * 1e3 for recv, t, _ in window])
    print(f"AR stream: {rate:.1f} frames/s, peer {fps:.1f} frames/s, behind the camera frame p50 "
          f"{np.median(delays):.0f} ms p90 {np.percentile(delays, 90):.0f} ms (bench_view measures it)")
    for _, _, jpeg in window:
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (480, 640, 3)
    # The view is composed in a process of its own and drops a frame only when composing falls behind
    # the peer, so the page's rate is the peer's own. Counts in a 3 s window are whole frames: at a loaded
    # box's 1-2 frames/s one frame is already 20 %, so the window may differ by one frame beyond the 20 %.
    assert rate > 0 and abs(rate - fps) <= max(0.2 * fps, 1.0 / 3.0 + 1e-9), (rate, fps)


def test_the_ar_page_draws_the_stream_in_the_browser(room, browser):
    browser.get(f"http://127.0.0.1:{room['ar']}/")
    assert wait_until(lambda: _js(browser, "return window.coplanarAR.drawn") >= 10, 10.0, 0.2)
    assert _js(browser, "return [document.getElementById('arview').width, coplanar.bad]") == [640, 0]


def test_a_peer_whose_token_is_gone_is_shown_lost(room):
    b = room["procs"]["b"]
    b.send_signal(signal.SIGINT)
    b.wait(timeout=15)
    # SIGINT closes b's session: its token's DELETE arrives at once (a silent loss: within the lease).
    assert wait_until(lambda: _peers(_state(room["web"]))["b"]["shown"] == "lost", 5.0, 0.1)
    assert _peers(_state(room["web"]))["a"]["shown"] == "ok"


def test_a_replayed_recording_shows_the_same_peers(room):
    for p in room["procs"].values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            p.wait(timeout=15)
    rec = room["rec"]
    time.sleep(0.3)
    rec.send_signal(signal.SIGINT)
    assert rec.wait(timeout=20) == 0, rec.stderr.read()
    zport, web = free_ports(2)
    view = subprocess.Popen([sys.executable, "-m", "coplanar",
                             "view", "--no-multicast", "--room", ROOM, "--port", str(web),
                             "--listen", f"tcp/127.0.0.1:{zport}"], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    replay = None
    try:
        assert wait_listening(zport) and wait_listening(web)
        replay = subprocess.Popen([sys.executable, "-m", "coplanar", "replay", str(room["recording"]), "--no-multicast",
                                   "--connect", f"tcp/127.0.0.1:{zport}"], cwd=ROOT, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)

        def both():
            ps = _peers(_state(web))
            return all(ps.get(p, {}).get("pose") is not None for p in PEERS)

        assert wait_until(both, 20.0, 0.2), _state(web)
        s = _state(web)
        assert sorted(_peers(s)) == sorted(PEERS)
    finally:
        for p in (replay, view):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
