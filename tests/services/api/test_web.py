"""The live page in a real headless browser, and its event stream over HTTP.

The browser test drives Debian's chromium (``apt-get install chromium``; ``.ci/run`` installs
it) with Playwright, never Playwright's own browser download: a daemon on real Zenoh on
loopback, the API on a free port, the page opened while the twin still warms up; then a
passage and its dispenses published from another Zenoh session must show up on the page, and
a what-if must render baseline and scenario, and an optimisation its proposal beside today's
settings (then applied with the key). The screenshot goes to the test's tmp dir and
to ``out/web/live-page.png``.
"""

import datetime as dt
import json
import re
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx2
import pytest
import zenoh

from schemas.loading import load_line
from services.api import ApiServer, LocalSource, MemorySource, create_app
from services.core.handler import TwinHandler
from services.core.inputs import dispense_event, passage_event
from services.daemon.daemon import Daemon
from services.daemon.settings import DaemonSettings
from tests.ci import skip_unless_ci
from tests.services.zenoh_util import Collector, client_config, free_port, listen_settings, wait_for
from twin.controllers import controller_dispenses
from twin.events import Dispense, Passage
from twin.line_model import LineModel
from twin.model import TwinModel
from twin.traffic import passages_for_day

ROOT = Path(__file__).resolve().parents[3]
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
]
DAY = dt.date(2026, 12, 14)


def first_groups(line: LineModel, n: int) -> list[tuple[Passage, list[Dispense]]]:
    """The first ``n`` passages of a demo day with the dispenses the lubricators give them."""
    model = TwinModel(line)
    groups = []
    for passage in passages_for_day(line, DAY)[:n]:
        dispenses = controller_dispenses(model, passage)
        model.apply_passage(passage, dispenses)
        groups.append((passage, dispenses))
    return groups


PAGE_COLOURS = {"grey": (163, 171, 181), "left": (0, 114, 178), "right": (213, 94, 0),
                "white": (255, 255, 255), "none": (0, 0, 0),
                "traction": (106, 61, 154), "braking": (179, 38, 30)}
"""The page's no-contact grey, rail colours (app.js NO_CONTACT, COLORS), white, and nothing
drawn (a transparent canvas pixel reads 0,0,0), the adhesion plot's traction and braking
minimum lines (app.js TRACTION, BRAKING)."""


def nearest(rgb: str) -> str:
    """Which of PAGE_COLOURS a canvas pixel ("r,g,b", antialiased) is closest to."""
    got = [int(v) for v in rgb.split(",")]
    return min(PAGE_COLOURS, key=lambda k: sum((a - b) ** 2 for a, b in zip(got, PAGE_COLOURS[k],
                                                                          strict=True)))


def browser_missing() -> str | None:
    """Why the browser test cannot run here, or None."""
    if not CHROMIUM.exists():
        return (f"Debian's chromium is not installed ({CHROMIUM} missing): run "
                "`apt-get install -y chromium chromium-driver` (.ci/run does)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright package is missing: pip install -e '.[dev]'"
    return None


# ----- the event stream over HTTP, on handlers in memory (polled: no bus) -----------------------


def sse_events(lines: Iterator[str]) -> Iterator[tuple[str, Any]]:
    """(event, data) of a text/event-stream, parsing ``data`` as JSON."""
    name, data = "message", list[str]()
    for line in lines:
        if line == "":
            if data:
                yield name, json.loads("\n".join(data))
            name, data = "message", []
        elif line.startswith("event:"):
            name = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


def test_the_stream_starts_with_the_state_then_sends_changes(demo_line: LineModel) -> None:
    handler = TwinHandler(TwinModel(demo_line))
    source = MemorySource({"demo": handler})
    server = ApiServer(create_app(source), "127.0.0.1", 0).start()
    groups = first_groups(demo_line, 5)
    try:
        with httpx2.Client(base_url=server.url, timeout=10.0) as http:
            assert http.get("/").headers["location"] == "/ui/"
            page = http.get("/", follow_redirects=True)
            assert page.status_code == 200 and '<script src="app.js">' in page.text
            assert http.get("/ui/app.js").headers["content-type"].startswith("text/javascript")
            missing = http.get("/v1/lines/nope/live")
            assert missing.status_code == 404 and "unknown line" in missing.json()["error"]["message"]
            assert http.get("/v1/lines/demo/live", params={"interval_ms": 1}).status_code == 422
            with http.stream("GET", "/v1/lines/demo/live", params={"interval_ms": 50}) as stream:
                assert stream.headers["content-type"].startswith("text/event-stream")
                events = sse_events(stream.iter_lines())
                assert next(events) == ("status", {"state": "live", "reason": None})
                first = [next(events) for _ in range(13)]  # 2 tracks x 2 rails x 3 quantities, summary
                fields = {(d["track"], d["rail"], d["quantity"]): d for k, d in first if k == "field"}
                assert len(fields) == 12 and {d["seq"] for d in fields.values()} == {0}
                assert fields["T1", "left", "adhesion_mu"]["contact_spans"] == [[0, 5600]]
                assert fields["T1", "left", "mu"]["count"] == 5600
                assert [d["seq"] for k, d in first if k == "summary"] == [0]
                with source.lock:  # the twin moves on: the poll sends the new state
                    for passage, dispenses in groups:
                        for dispense in dispenses:
                            handler.handle(dispense_event(dispense))
                        handler.handle(passage_event(passage))
                later = [next(events) for _ in range(13)]
                assert {d["seq"] for _, d in later} == {handler.seq}
        stopping = time.monotonic()
        with httpx2.Client(base_url=server.url, timeout=10.0) as http, \
                http.stream("GET", "/v1/lines/demo/live") as stream:
            ended = threading.Event()

            def drain() -> None:
                for _ in stream.iter_lines():
                    pass
                ended.set()

            reader = threading.Thread(target=drain, daemon=True)
            reader.start()
            time.sleep(0.3)
            server.stop()  # an open stream must not hold the shutdown up
            assert ended.wait(5.0)
        assert time.monotonic() - stopping < 4.0
    finally:
        server.stop()


# ----- the page in a browser ---------------------------------------------------------------------



def wait_js(page: Any, expression: str, timeout: float) -> None:
    """Poll ``expression`` in the page until true (``timeout`` in ms).

    Not ``wait_for_function``: that evaluates a string with ``eval``, which the page's
    Content-Security-Policy (no 'unsafe-eval') rightly refuses; ``evaluate`` is not affected,
    so the page runs under its real CSP and a violation shows up as a console error.
    """
    deadline = time.monotonic() + timeout / 1000.0
    while not page.evaluate(expression):
        assert time.monotonic() < deadline, f"timed out after {timeout} ms waiting for {expression}"
        time.sleep(0.05)

PAGE_KEY = "page-test-key-0123456789abcdef0123456789"


@pytest.fixture
def twin(tmp_path: Path) -> Iterator[tuple[Daemon, ApiServer, int]]:
    port = free_port()
    settings = DaemonSettings(state_dir=tmp_path / "state", zenoh=listen_settings(port),
                              command_key=PAGE_KEY)
    daemon = Daemon(settings, [load_line("demo")])
    server = ApiServer(create_app(LocalSource(daemon), open_source=False), "127.0.0.1", free_port())
    server.start()  # up before the daemon, as `lubtwin daemon` does: the page waits for the twin
    try:
        yield daemon, server, port
    finally:
        server.stop()
        if daemon.session is not None:
            daemon.stop()
        else:
            daemon.journal.close()


def test_the_page_draws_the_field_follows_passages_and_runs_a_whatif(
    twin: tuple[Daemon, ApiServer, int], tmp_path: Path, demo_line: LineModel
) -> None:
    missing = browser_missing()
    if missing is not None:
        skip_unless_ci(f"browser test not run: {missing}")
    from playwright.sync_api import sync_playwright

    daemon, server, port = twin
    started = threading.Thread(target=daemon.start, name="daemon-start")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True,
            args=CHROMIUM_FLAGS, viewport={"width": 1440, "height": 1000},
        )
        try:
            page = browser.new_page()
            problems: list[str] = []
            page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
            page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
            expected = "status of 503"  # the page asks for the line while the twin warms up
            page.goto(server.url)  # "/" redirects to the page
            page.wait_for_selector("#conn.waiting")  # the twin is still loading
            started.start()
            # the field is drawn: both tracks at the state the daemon starts with (#0)
            wait_js(page,
                "document.querySelector('#conn').textContent === 'live' &&"
                " [...document.querySelectorAll('canvas[data-track]')].every(c => c.dataset.seq === '0')",
                timeout=30_000,
            )
            started.join()
            assert page.inner_text("#seq") == "#0"
            before = page.evaluate("window.lubtwin.stats('T1')")
            assert before["muMin"] == {"left": pytest.approx(0.45), "right": pytest.approx(0.45)}
            # the second plot: top-of-rail mu of both rails (dry at the start) and the traction
            # and braking minimum lines at the line's thresholds, from GET /v1/lines/demo
            wait_js(page, "[...document.querySelectorAll('canvas[data-adhesion-track]')]"
                    ".every(c => c.dataset.seq === '0')", timeout=10_000)
            line_json = httpx2.get(f"{server.url}/v1/lines/demo", timeout=10).json()
            dry, alarms = line_json["tor_mu_dry"], line_json["alarms"]
            assert before["adhesionMin"] == {"left": pytest.approx(dry), "right": pytest.approx(dry)}

            def adhesion_colours(mu: float) -> set[str]:  # over 50 m: the minima are dashed
                return {nearest(c) for x in range(1100, 1150, 2)
                        for c in page.evaluate(f"window.lubtwin.adhesionPixel('T1', {x}, {mu})")}

            for mu, colour in ((alarms["traction_mu"], "traction"), (alarms["braking_mu"], "braking"),
                               (dry, "left")):  # both rails at dry: the left one shows under
                assert colour in adhesion_colours(mu), (mu, colour, adhesion_colours(mu))
            assert not adhesion_colours(0.3) & {"traction", "braking", "left", "right"}
            assert before["lubMaxMg"] == {"left": 0.0, "right": 0.0}
            # where no flange touches, mu is drawn grey: the spans the page holds are the REST
            # field's, and pixels on the 0.45 line are grey on tangent track (1100 m), the
            # outer rail's colour in curve C4 (690-1010 m, turns left: right rail outside)
            rest = {rail: httpx2.get(f"{server.url}/v1/lines/demo/state/fields/T1/{rail}",
                                     timeout=10).json()["contact_spans"] for rail in ("left", "right")}
            assert before["contactSegments"] == {
                rail: sum(b - a for a, b in spans) for rail, spans in rest.items()}
            assert all(before["contactSegments"].values())
            tangent = {nearest(c) for c in page.evaluate("window.lubtwin.muPixel('T1', 1100, 0.45)")}
            curve = {nearest(c) for c in page.evaluate("window.lubtwin.muPixel('T1', 850, 0.45)")}
            assert "grey" in tangent and not tangent & {"left", "right"}, tangent
            assert "right" in curve, curve
            assert page.locator("#curves tbody tr").count() == 44  # 22 curves on each track
            # ids in natural order: C2 before C11 (a string sort puts C10 after C1), on both
            # tracks (T2 runs reversed: its chainage order is C22 first)
            shown = page.eval_on_selector_all(
                "#curves tbody tr", "rows => rows.map(r => r.dataset.curve)")
            assert shown == [f"{t}/C{k}" for t in ("T1", "T2") for k in range(1, 23)]
            lub_ids = page.eval_on_selector_all(
                "#lubricators tbody tr td:first-child", "cells => cells.map(c => c.textContent)")
            assert sorted(lub_ids) == sorted(demo_line.lubricators)

            def numbers(lub_id: str) -> tuple[int, ...]:
                return tuple(int(n) for n in re.findall(r"\d+", lub_id))

            assert lub_ids == sorted(lub_ids, key=numbers)
            options = page.eval_on_selector_all(
                ".wi-lub option", "opts => opts.map(o => o.value)")
            assert options == sorted(options, key=numbers)

            # passages with their dispenses from another session: the first 40 of a day
            groups = first_groups(demo_line, 40)
            assert groups[4][0].track == "T1" and groups[4][1], "the fifth passage is lubricated"
            with zenoh.open(client_config(port)) as session:
                acks = Collector()
                session.declare_subscriber("lubtwin/demo/acks", acks)
                time.sleep(0.3)
                block = zenoh.CongestionControl.BLOCK
                for passage, dispenses in groups:
                    for dispense in dispenses:
                        session.put("lubtwin/demo/events/dispense",
                                    dispense_event(dispense).model_dump_json(), congestion_control=block)
                    session.put("lubtwin/demo/events/passage",
                                passage_event(passage).model_dump_json(), congestion_control=block)
                count = sum(1 + len(d) for _, d in groups)
                wait_for(lambda: acks.count() >= count, what="the events' acks")
            seq = daemon.lines["demo"].handler.seq
            wait_js(page,
                f"document.querySelector('#seq').textContent === '#{seq}' &&"
                f" document.querySelector('canvas[data-track=T1]').dataset.seq === '{seq}' &&"
                " document.querySelector('#passages').textContent === '40'",
                timeout=10_000,
            )
            after = page.evaluate("window.lubtwin.stats('T1')")
            assert after["seq"] == seq
            assert min(after["muMin"].values()) < 0.3  # grease laid: mu fell below dry
            assert max(after["lubMaxMg"].values()) > 0.0
            # the curve table follows the summary, sent after the fields: wait for it too
            # curve 2 (T1-C2-1, a flange greaser; curve 4's unit feeds the top of rail, issue 12)
            wait_js(page, "!document.querySelectorAll(\"#curves tbody tr[data-curve='T1/C2'] td\")[5]"
                    ".textContent.startsWith('0 /')", timeout=10_000)
            greased = page.locator("#curves tbody tr[data-curve='T1/C2'] td").nth(5).inner_text()
            assert not greased.startswith("0 /"), greased  # curve 2 has a lubricated length now
            # the grease balance table: the daemon's figures, dispensed as the shots sent (the
            # tables re-render at most every TABLE_EVERY_MS, after the header)
            flange = {lub.id for lub in daemon.lines["demo"].handler.model.line.lubricators.values()
                      if lub.kind == "flange"}  # the table is the gauge face's balance
            shot_g = sum(d.mass_g for _, ds in groups for d in ds if d.lubricator in flange)
            page.wait_for_function(
                "expected => [...document.querySelectorAll('#balance tbody tr')].some(r =>"
                " r.cells[0].textContent === 'dispensed' &&"
                " Math.abs(parseFloat(r.cells[1].textContent.replace(/,/g, '')) - expected) < 0.05)",
                arg=shot_g, timeout=10_000)
            balance = dict(page.eval_on_selector_all(
                "#balance tbody tr", "rows => rows.map(r => [...r.cells].map(c => c.textContent))"))
            assert float(balance["dispensed"].replace(",", "")) == pytest.approx(shot_g, abs=0.05)
            assert {"opening", "consumed", "on the rails", "on the fleet's wheels",
                    "residual"} <= set(balance)
            assert abs(float(balance["residual"])) < 0.05
            # the zone table: every rail's upstream stretch and zones, their shots adding up
            zones = page.eval_on_selector_all(
                "#zone-balance tbody tr[data-zone]",
                "rows => rows.map(r => [...r.cells].map(c => c.textContent))")
            assert len(zones) == sum(len(z) + 1 for z in demo_line.zones.values())
            dispensed = sum(float(row[2].replace(",", "")) for row in zones)
            assert dispensed == pytest.approx(shot_g, abs=0.05 * len(zones))

            see_field_readings(page, server, port, groups)

            # a what-if: the form starts with one lubricator switched off
            page.fill("#wi-count", "12")
            page.click("#wi-run")
            page.wait_for_selector("#wi-totals tr.scenario", timeout=20_000)
            totals = page.locator("#wi-totals tbody tr")
            assert [totals.nth(i).get_attribute("class") for i in range(3)] == [
                "baseline", "scenario", "delta"]
            assert page.locator("#wi-curves tbody tr.baseline").count() >= 1
            assert page.locator("#wi-curves tbody tr.scenario").count() >= 1
            assert page.locator("#wi-lubricators tr.scenario td").nth(2).inner_text() == "off"
            assert page.locator("canvas[data-whatif-track]").count() >= 1
            answer = page.evaluate("window.lubtwin.state.whatif")
            assert answer["horizon"]["passages"] == 12 and answer["rerun_tracks"] == ["T1", "T2"]
            grease = [float(totals.nth(i).locator("td").nth(1).inner_text().replace(",", ""))
                      for i in range(2)]
            assert grease[1] < grease[0]  # the scenario dispenses less: one lubricator is off

            # a PATCH is a desired setting: the table says so until the unit reports it (no
            # gateway runs here), while the model keeps the reported settings
            cell = "#lubricators tbody tr:has(td:first-child:text-is('T1-C4-1')) td.desired"
            assert page.inner_text(cell) == "as reported"
            done = httpx2.patch(f"{server.url}/v1/lines/demo/lubricators/T1-C4-1",
                                json={"enabled": False}, headers={"X-API-Key": PAGE_KEY})
            assert done.status_code == 200, done.text
            wait_js(page,
                "[...document.querySelectorAll('#lubricators tbody tr')]"
                ".find(r => r.cells[0].textContent === 'T1-C4-1')"
                "?.querySelector('td.desired')?.textContent === 'pending: disabled'",
                timeout=10_000)
            assert daemon.lines["demo"].handler.model.settings["T1-C4-1"].enabled is True

            # an optimisation: started from the panel, its progress shown, then the proposal
            # beside today's settings, the front plotted, and applied with the key
            page.fill("#opt-hours", "1")
            page.click("#opt-start")
            page.wait_for_selector("#opt-lubricators tbody tr", timeout=120_000)
            job = page.evaluate("window.lubtwin.state.optimise.job")
            assert job["status"] == "done" and page.inner_text("#opt-status").startswith("done")
            served = httpx2.get(f"{server.url}/v1/lines/demo/optimise/{job['id']}", timeout=10).json()
            result = served["result"]
            rows = page.eval_on_selector_all(
                "#opt-lubricators tbody tr", "rows => rows.map(r => r.dataset.lubricator)")
            assert sorted(rows) == sorted(p["id"] for p in result["lubricators"])
            assert page.locator("#opt-curves tbody tr").count() == len(result["curves"])
            totals = page.locator("#opt-totals tbody tr")
            assert [totals.nth(i).locator("td").first.inner_text() for i in range(3)] == [
                "today", "proposed", "difference"]
            grease = [float(totals.nth(i).locator("td").nth(1).inner_text().replace(",", ""))
                      for i in range(2)]
            assert grease == [pytest.approx(result[k]["grease_g_per_day"], abs=0.05)
                              for k in ("today", "proposed")]
            points = page.get_attribute("#opt-front", "data-points")
            assert points == str(len(result["evaluated"]) + len(result["front"]))
            page.fill("#opt-key", PAGE_KEY)
            page.click("#opt-apply")
            page.wait_for_selector("#opt-applied tbody tr", timeout=20_000)
            applied = page.evaluate("window.lubtwin.state.optimise.applied")
            assert page.locator("#opt-applied tbody tr").count() == len(result["lubricators"])
            assert page.locator("#opt-applied tbody tr.sent").count() == applied["sent"]
            for row in applied["lubricators"]:  # sent ones are desired now (no gateway runs)
                if row["outcome"] == "sent":
                    lub = httpx2.get(f"{server.url}/v1/lines/demo/lubricators/{row['lubricator']}",
                                     timeout=10).json()
                    assert lub["settings"]["desired"]["controller"] == row["controller"]

            page.wait_for_timeout(300)  # let the last frame paint
            shot = tmp_path / "live-page.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 20_000
            (ROOT / "out" / "web").mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, ROOT / "out" / "web" / "live-page.png")
            assert [p for p in problems if expected not in p] == []
        finally:
            browser.close()
            if started.is_alive():
                started.join()


# ----- the API docs offline ---------------------------------------------------------------------


def test_the_api_docs_render_with_nothing_fetched_off_the_host(tmp_path: Path, demo_line: LineModel) -> None:
    missing = browser_missing()
    if missing is not None:
        skip_unless_ci(f"browser test not run: {missing}")
    from playwright.sync_api import Route, sync_playwright

    app = create_app(MemorySource({"demo": TwinHandler(TwinModel(demo_line))}))
    server = ApiServer(app, "127.0.0.1", free_port()).start()
    off_host: list[str] = []

    def loopback_only(route: Route) -> None:  # as if offline: anything off the host fails
        host = route.request.url.split("/")[2].split(":")[0] if "://" in route.request.url else ""
        if route.request.url.startswith(("data:", "blob:")) or host == "127.0.0.1":
            route.continue_()
        else:
            off_host.append(route.request.url)
            route.abort("internetdisconnected")

    try:
        operations = sum(len(ops) for ops in app.openapi()["paths"].values())
        with sync_playwright() as playwright:
            browser = playwright.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=str(CHROMIUM), headless=True,
                args=CHROMIUM_FLAGS,
            )
            try:
                browser.route("**/*", loopback_only)
                page = browser.new_page()
                problems: list[str] = []
                page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
                page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
                page.goto(server.url + "/docs")
                page.wait_for_selector(".opblock", timeout=20_000)
                assert page.locator(".opblock").count() == operations
                assert "/v1/lines/{line}/whatif" in page.inner_text("#swagger-ui")
                page.goto(server.url + "/redoc")
                page.wait_for_selector("[data-section-id^='operation/']", timeout=20_000)
                assert page.locator("[data-section-id^='operation/']").count() == operations
                assert "lubtwin API" in page.inner_text("h1")
            finally:
                browser.close()
        assert off_host == []
        # CSP refusals of ReDoc's CDN logo are the only console errors allowed
        assert [p for p in problems if "Content Security Policy" not in p] == []
    finally:
        server.stop()


# ----- field readings on the page (issue 13): measured points over the predicted mu ---------

READING_COLOURS = {"measured": (204, 121, 167), "predicted_at": (0, 158, 115), "right": (213, 94, 0),
                   "white": (255, 255, 255), "none": (0, 0, 0)}
"""app.js MEASURED (a reading's dot and sigma bar), PREDICTED_AT (the open square of the
twin's prediction at the reading's time), the right rail's colour, white, nothing drawn."""


def see_field_readings(
    page: Any, server: ApiServer, port: int, groups: list[tuple[Passage, list[Dispense]]],
) -> None:
    """Three gauge-face readings in T1's curve C4 show as points and in the residual table.

    Timed between two passages of T1 (a reading's prediction is the state as of its time);
    the table's bias is checked against the mean of ``measured - predicted`` of the API's own
    residuals, and each reading's dot against the canvas pixel at (chainage, measured).
    """
    t1 = sorted(p.exit_time_ns for p, _ in groups if p.track == "T1")
    at = (t1[5] + t1[6]) // 2
    rows = [(720.0, 0.17), (800.0, 0.24), (900.0, 0.33)]
    with zenoh.open(client_config(port)) as session:
        acks = Collector()
        session.declare_subscriber("lubtwin/demo/acks", acks)
        time.sleep(0.3)
        for i, (x, mu) in enumerate(rows):
            reading = {"kind": "friction", "event_id": f"page-reading-{i}", "time_ns": at + i * 10**9,
                       "track": "T1", "rail": "right", "chainage_m": x, "interface": "gauge_face",
                       "mu": mu, "sigma": 0.03, "instrument": "hand_tribometer"}
            session.put("lubtwin/demo/events/measurement", json.dumps(reading))
        wait_for(lambda: acks.count() >= len(rows), what="the readings' acks")
    answer = httpx2.get(f"{server.url}/v1/lines/demo/residuals",
                        params={"track": "T1", "curve": "C4"}, timeout=10).json()
    kept = [r for r in answer["residuals"] if r["event_id"].startswith("page-reading-")]
    assert len(kept) == 3
    bias = sum(r["measured"] - r["predicted"] for r in kept) / 3
    row = "#residuals tbody tr[data-residual-curve='T1/C4/gauge_face/mu']"
    wait_js(page, f"document.querySelector(\"{row}\")?.cells[4].textContent === '3' &&"
            " document.querySelector('#rd-canvas').dataset.points === '3'", timeout=10_000)
    assert float(page.locator(row).locator("td").nth(5).inner_text()) == pytest.approx(bias, abs=6e-4)

    def nearest_reading(rgb: str) -> str:
        got = [int(v) for v in rgb.split(",")]
        return min(READING_COLOURS, key=lambda k: sum(
            (a - b) ** 2 for a, b in zip(got, READING_COLOURS[k], strict=True)))

    def colours(x: float, mu: float, dx_px: float = 0.0) -> set[str]:
        return {nearest_reading(c) for c in page.evaluate(f"window.lubtwin.readingPixel({x}, {mu}, {dx_px})")}

    predicted = {r["chainage_m"]: r["predicted"] for r in kept}
    for x, mu in rows:
        # the dot (radius 4 px) beside the 1.5 px sigma bar, at the measured mu
        assert colours(x, mu, 2.5) == {"measured"}, (x, mu, colours(x, mu, 2.5))
        assert "measured" not in colours(x, mu, 9.0)
        # the open square's right edge (3.5 px from its centre) at the predicted mu
        assert "predicted_at" in colours(x, predicted[x], 3.5), (x, colours(x, predicted[x], 3.5))
    empty = {nearest_reading(c) for c in page.evaluate("window.lubtwin.readingPixel(760, 0.40)")}
    assert "measured" not in empty, empty
