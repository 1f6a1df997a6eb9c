"""``python -m gcs console`` in a real headless Chromium (Debian's, driven by Selenium through
Debian's chromedriver: nothing is downloaded), against a real simulator and a real ``gcs fly``.

Chromium comes from ``scripts/setup-browser.sh`` (``make test`` runs it). ``MAVNAV_SCREENSHOTS=1``
also writes the README's screenshot (docs/img/console.png).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import shutil
import signal
import statistics
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import pytest
import zenoh

from shared.keys import Keyspace
from shared.messages import Event, State, decode
from shared.transport import Presence, wait_until
from tests.conftest import REPO, Procs, free_port, zenoh_flags

log = logging.getLogger(__name__)
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


def _need_browser() -> None:
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        pytest.fail(f"no {CHROMIUM} / {CHROMEDRIVER}: run scripts/setup-browser.sh (make test does)")


class Watch:
    """States and events of the vehicle, from the test's own session."""

    def __init__(self, s: zenoh.Session, keys: Keyspace) -> None:
        self.states: list[State] = []
        self.events: list[tuple[float, Event]] = []
        self.subs = [
            s.declare_subscriber(
                keys.state(), lambda x: self.states.append(decode(x.payload.to_bytes(), State))
            ),
            s.declare_subscriber(
                keys.event_any(),
                lambda x: self.events.append((time.monotonic(), decode(x.payload.to_bytes(), Event))),
            ),
        ]

    def state(self) -> State:
        return self.states[-1]

    def speed(self) -> float:
        st = self.states[-1]
        return math.hypot(st.vel_cm_s[0], st.vel_cm_s[1])

    def event(self, code: str, after: float, origin: str | None = None, text: str = "") -> Event | None:
        return next(
            (
                e
                for at, e in list(self.events)
                if at > after and e.code == code and origin in (None, e.origin) and text in e.text
            ),
            None,
        )

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def start_console(procs: Procs, endpoint: str, vehicle: str, *extra: str) -> tuple[Any, str]:
    port = free_port()
    p = procs.start(
        "-m", "gcs", "console", "--port", str(port), *extra,
        *zenoh_flags(endpoint, listen=False), "--vehicle", vehicle, name="console",
    )  # fmt: skip
    assert wait_until(lambda: "console for" in Procs.output(p) or p.poll() is not None, 30), Procs.output(p)
    m = re.search(r"(http://127\.0\.0\.1:\d+/\?token=\S+)", Procs.output(p))
    assert m is not None, Procs.output(p)
    return p, m.group(1)


def browser() -> Any:
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--window-size=1400,1000",
    ):
        opts.add_argument(a)
    d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    d.set_page_load_timeout(30)
    d.set_script_timeout(10)
    return d


def page_stats(d: Any) -> dict[str, Any]:
    return dict(d.execute_script("return Object.assign({}, window.mavnav);"))


def camera_digest(d: Any) -> str:
    """A digest of the camera image's pixels as the page shows them (changes when frames change)."""
    return str(
        d.execute_script(
            "const i=document.getElementById('camera'); const c=document.createElement('canvas');"
            "c.width=64; c.height=48; const g=c.getContext('2d'); g.drawImage(i,0,0,64,48);"
            "const p=g.getImageData(0,0,64,48).data; let h=0; for (let k=0;k<p.length;k+=7) h=(h*31+p[k])|0;"
            "return String(h);"
        )
    )


def click(d: Any, element_id: str) -> None:
    d.find_element("id", element_id).click()


@pytest.fixture
def flight(hub: zenoh.Session, zenoh_endpoint: str, procs: Procs) -> Iterator[dict[str, Any]]:
    """A simulator flown by ``gcs fly`` (the shipped policy on simulator depth) and a console."""
    _need_browser()
    keys = Keyspace(vehicle="console")
    watch = Watch(hub, keys)
    z = [*zenoh_flags(zenoh_endpoint, listen=False), "--vehicle", keys.vehicle]
    sim = procs.start(
        "-m", "sim", "--arena", "hallway", "--publish-depth", "--operator-land-s", "3", *z, name="sim"
    )  # fmt: skip
    alive = Presence(hub, keys.alive_any())
    try:
        assert alive.wait_for(lambda a: keys.alive("sim") in a, 60), Procs.output(sim)
        # With the reflex on (the simulator's depth is metric): the page shows what it did.
        pilot = procs.start(
            "-m", "gcs", "fly", "--takeoff", "--depth", "sim-truth", "--reflex", *z, name="pilot"
        )  # fmt: skip
        console, url = start_console(procs, zenoh_endpoint, keys.vehicle)
        assert wait_until(lambda: bool(watch.states) and watch.state().flying, 90), Procs.output(pilot)[
            -3000:
        ]
        yield {"keys": keys, "watch": watch, "sim": sim, "pilot": pilot, "console": console, "url": url}
    finally:
        alive.close()
        watch.close()


def test_console_watch_take_control_teleop_close_release_land_emergency(flight: dict[str, Any]) -> None:
    from selenium.webdriver.common.action_chains import ActionChains

    w: Watch = flight["watch"]
    d = browser()
    try:
        d.get(flight["url"])
        # Live: camera frames that change, the policy's view, a 7x7 heatmap with the chosen cell.
        assert wait_until(lambda: page_stats(d)["frames"] > 20 and page_stats(d)["decisions"] >= 2, 30), (
            page_stats(d)
        )
        first = camera_digest(d)
        assert wait_until(lambda: camera_digest(d) != first, 10), "the camera image did not change"
        assert page_stats(d)["views"] >= 1
        cells = d.find_elements("css selector", "#grid div")
        assert len(cells) == 49 and len(d.find_elements("css selector", "#grid div.chosen")) == 1
        info = d.find_element("id", "decision-info").get_attribute("textContent")
        shown = r"reflex: (pass, [\d.]+ m clear|veto of the policy's \d+|boxed in, turning)"
        assert re.search(shown, info), info
        assert not d.find_element("id", "stale").is_displayed()
        assert wait_until(lambda: page_stats(d)["mapBoxes"] > 4, 5)  # the hallway's walls (sim/map)
        lat = page_stats(d)["latencies"]
        p50 = statistics.median(lat)
        log.info(
            "camera latency (frame stamp -> shown in the page): p50 %.0f ms over %d frames", p50, len(lat)
        )
        assert 0 < p50 < 1000, p50
        if os.environ.get("MAVNAV_SCREENSHOTS") == "1":
            d.save_screenshot(str(REPO / "docs" / "img" / "console.png"))

        # Take control: the vehicle latches the pilot out; the pilot holds.
        t = time.monotonic()
        click(d, "take")
        assert wait_until(lambda: w.event("operator_latched", t) is not None, 5)
        assert wait_until(lambda: w.event("pilot_hold", t, "pilot", "operator") is not None, 5)
        assert wait_until(lambda: page_stats(d)["inControl"], 5)
        assert wait_until(lambda: w.speed() < 3, 5)

        # Keyboard teleop: holding W flies forward; letting go stops it.
        st0 = w.state()
        assert st0.pose_m is not None
        body = d.find_element("tag name", "body")
        ActionChains(d).key_down("w", body).perform()
        time.sleep(1.5)
        moving = w.speed()
        ActionChains(d).key_up("w", body).perform()
        st1 = w.state()
        assert st1.pose_m is not None
        assert moving > 10 or math.dist(st0.pose_m[:2], st1.pose_m[:2]) > 0.2, (
            moving,
            st0.pose_m,
            st1.pose_m,
        )
        assert wait_until(lambda: w.speed() < 3, 3)

        # Close the page while a key is held: the vehicle stops within the rc ttl (300 ms).
        ActionChains(d).key_down("w", body).perform()
        assert wait_until(lambda: w.speed() > 10, 3)
        d.quit()
        t_closed = time.monotonic()
        assert wait_until(lambda: w.speed() < 5, 2.0), w.speed()
        log.info("page closed with a key held: below 5 cm/s after %.2f s", time.monotonic() - t_closed)
    finally:
        with contextlib.suppress(Exception):  # quit already (the page-close check)
            d.quit()

    # A new page: release gives the pilot back; it resumes.
    d = browser()
    try:
        d.get(flight["url"])
        assert wait_until(lambda: page_stats(d)["ticks"] > 2, 15)
        click(d, "take")
        assert wait_until(lambda: page_stats(d)["inControl"], 5)
        t = time.monotonic()
        click(d, "release")
        assert wait_until(lambda: w.event("operator_released", t) is not None, 5)
        assert wait_until(lambda: w.event("pilot_resume", t, "pilot") is not None, 10)
        # Land: flying false within 10 s.
        click(d, "take")
        assert wait_until(lambda: page_stats(d)["inControl"], 5)
        t = time.monotonic()
        click(d, "land")
        # A descent at 50 cm/s from the hover takes 2-3 s; on a loaded machine the simulator's
        # clock runs late (seen: 4 cm above the floor after 5 s, three jobs on 2 cores).
        assert wait_until(lambda: not w.state().flying, 10), w.state()
        log.info("Land pressed -> flying false after %.2f s", time.monotonic() - t)
        # Take off again, then Emergency (two presses): motors off, it falls.
        click(d, "takeoff")
        assert wait_until(lambda: w.state().flying and w.event("took_off", t) is not None, 10)
        click(d, "emergency")
        assert w.event("emergency", t) is None  # one press only arms it
        t_em = time.monotonic()
        click(d, "emergency")
        assert wait_until(lambda: w.event("emergency", t) is not None, 3)
        assert wait_until(lambda: not w.state().flying, 5)
        # A failsafe landing shows with its cause: airborne again, control back to the pilot, then
        # the pilot is killed; the simulator's pilot-loss rule lands it (5 s) and says why.
        assert wait_until(lambda: w.event("landed", t_em) is not None, 5)  # the fall is over
        t = time.monotonic()
        click(d, "takeoff")
        assert wait_until(lambda: w.state().flying and w.event("took_off", t) is not None, 10), [
            (e.code, e.cause, e.text) for a, e in w.events if a >= t
        ]
        t = time.monotonic()
        click(d, "release")
        assert wait_until(lambda: w.event("operator_released", t) is not None, 5)
        flight["pilot"].kill()
        flight["pilot"].wait(10)
        assert wait_until(lambda: w.state().landing_cause == "pilot_lost", 10), w.state()
        state = d.find_element("id", "state")
        assert wait_until(lambda: "pilot_lost" in state.text, 5), state.text
        assert "landing (pilot_lost)" in state.text or "no (landed: pilot_lost)" in state.text, state.text
        assert flight["console"].poll() is None, Procs.output(flight["console"])[-2000:]
        assert "Traceback" not in Procs.output(flight["console"])
    finally:
        d.quit()


def test_console_refuses_wrong_token_foreign_origin_and_host(zenoh_endpoint: str, procs: Procs) -> None:
    console, url = start_console(procs, zenoh_endpoint, "nobody", "--no-multicast")
    base, token = url.split("/?token=")

    def status(path: str, headers: dict[str, str] | None = None) -> int:
        req = urllib.request.Request(base + path, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=10) as r:
                return int(r.status)
        except urllib.error.HTTPError as e:
            return int(e.code)

    assert status(f"/?token={token}") == 200
    assert status("/") == 403
    assert status("/?token=wrong") == 403
    assert status(f"/static/console.js?token={token}") == 200
    assert status(f"/?token={token}", {"Origin": "http://evil.example"}) == 403
    # DNS rebinding: a foreign name resolving to 127.0.0.1 carries its own Host.
    assert status(f"/?token={token}", {"Host": "evil.example:80"}) == 403

    async def ws(origin: str | None, tok: str) -> int:
        headers = {"Origin": origin} if origin else {}
        async with aiohttp.ClientSession() as s:
            try:
                async with s.ws_connect(f"{base.replace('http', 'ws')}/ws?token={tok}", headers=headers) as c:
                    msg = await c.receive(timeout=10)
                    return 101 if msg.type == aiohttp.WSMsgType.TEXT else -1
            except aiohttp.WSServerHandshakeError as e:
                return e.status

    import asyncio

    assert asyncio.run(ws(base, token)) == 101
    assert asyncio.run(ws("http://evil.example", token)) == 403
    assert asyncio.run(ws(None, token)) == 403  # a websocket must say where it comes from
    assert asyncio.run(ws(base, "wrong")) == 403
    # Not on a non-local address without TLS.
    p = procs.start("-m", "gcs", "console", "--bind", "0.0.0.0", "--no-multicast", name="console-open")
    assert Procs.wait_exit(p, 30) == 2 and "SSH tunnel" in Procs.output(p)
    assert console.poll() is None


def test_killing_the_console_while_it_holds_control_hovers_then_lands(
    hub: zenoh.Session, zenoh_endpoint: str, procs: Procs
) -> None:
    keys = Keyspace(vehicle="consolekill")
    watch = Watch(hub, keys)
    z = [*zenoh_flags(zenoh_endpoint, listen=False), "--vehicle", keys.vehicle]
    sim = procs.start(
        "-m", "sim", "--arena", "testbed", "--density", "low", "--camera-size", "64x48", "--rate", "5",
        "--operator-land-s", "3", *z, name="sim",
    )  # fmt: skip
    alive = Presence(hub, keys.alive_any())
    try:
        assert alive.wait_for(lambda a: keys.alive("sim") in a, 60), Procs.output(sim)
        console, url = start_console(procs, zenoh_endpoint, keys.vehicle)
        assert alive.wait_for(lambda a: keys.alive("operator") in a, 10)
        base, token = url.split("/?token=")

        async def take_off() -> None:
            async with (
                aiohttp.ClientSession() as s,
                s.ws_connect(f"{base.replace('http', 'ws')}/ws?token={token}", headers={"Origin": base}) as c,
            ):
                await c.send_str(json.dumps({"t": "control", "take": True}))
                await c.send_str(json.dumps({"t": "cmd", "kind": "takeoff"}))
                await c.receive(timeout=10)

        import asyncio

        asyncio.run(take_off())
        assert wait_until(lambda: bool(watch.states) and watch.state().flying, 20), Procs.output(sim)[-2000:]
        assert wait_until(lambda: watch.event("took_off", 0) is not None, 10)
        t = time.monotonic()
        console.send_signal(signal.SIGKILL)
        console.wait(10)
        assert wait_until(lambda: watch.event("hover", t) is not None, 4), [e.code for _, e in watch.events]
        hover = watch.event("hover", t)
        assert hover is not None and hover.cause == "operator_lost"
        assert wait_until(lambda: watch.event("land", t) is not None, 6)
        land = watch.event("land", t)
        assert land is not None and land.cause == "operator_lost"
        at = next(a for a, e in watch.events if e is land)
        assert 2.5 <= at - t < 5.0, at - t
        assert wait_until(lambda: not watch.state().flying, 8)
        assert watch.state().landing_cause == "operator_lost", watch.state()
    finally:
        alive.close()
        watch.close()


def test_flight_plot_draws_the_arena_the_simulator_published(tmp_path: Path) -> None:
    """The pilot's top-down plot shows the walls from ``sim/map`` (grey) under the path (blue)."""
    import cv2
    import numpy as np

    from gcs.pilot.summary import plot_path
    from shared.messages import ArenaOutline

    outline = ArenaOutline(arena="t", extent=[0.0, 10.0, 0.0, 10.0], boxes=[[4.0, 0.0, 5.0, 10.0]])
    path = [(1.0, 5.0, 1.0), (3.5, 5.0, 1.0)]
    with_walls = plot_path(path, [], tmp_path / "a.png", outline=outline)
    without = plot_path(path, [], tmp_path / "b.png")
    assert with_walls is not None and without is not None
    grey = [int(np.all(cv2.imread(str(p)) == 140, axis=2).sum()) for p in (with_walls, without)]
    assert grey[0] > 1000 and grey[1] < 100, grey  # (a few anti-aliased pixels without walls)
