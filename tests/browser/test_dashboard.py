"""The dashboard in a real headless Chromium (Debian's package, driven by Playwright)."""

from __future__ import annotations

import re
import shutil

import pytest

from armm_server.config import ArmmConfig
from tests.conftest import client_for, served, token_for

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--disable-dev-shm-usage"]


@pytest.fixture
async def browser():
    """Chromium, launched before the daemon starts: the launch stalls this event loop a moment."""
    from playwright.async_api import async_playwright

    async with async_playwright() as p:
        instance = await p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            yield instance
        finally:
            await instance.close()


async def live_page(browser, address: str, config: ArmmConfig):
    """The dashboard open in a new tab with the suites' token (which holds control), once its
    telemetry is live."""
    page = await browser.new_page()
    await page.goto(f"http://{address}/?token={token_for(config)}")
    await page.wait_for_function("document.getElementById('conn').textContent === 'live'", timeout=10_000)
    return page


async def test_dashboard_goes_live_shows_both_arms_and_follows_a_target(config: ArmmConfig, tmp_path,
                                                                        browser) -> None:
    async with served(config) as (address, _system):
        page = await browser.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        await page.goto(f"http://{address}/?token={token_for(config)}")
        await page.wait_for_function("document.getElementById('conn').textContent === 'live'", timeout=10_000)
        await page.wait_for_selector("#arm-ur10 .state")
        await page.wait_for_selector("#arm-ur5 .state")
        assert await page.text_content("#arm-ur10 .state") == "idle"
        # the arm's link over RTDE: connected, with its packet rates
        link = "document.querySelector('#arm-ur10 .link').textContent"
        await page.wait_for_function(f"{link}.startsWith('connected, ') && !{link}.includes(' 0.0 states')",
                                     timeout=10_000)
        before = await page.text_content("#arm-ur10 .tcp")
        async with client_for(address, config) as client:
            response = await client.post("/api/v1/arms/ur10/target",
                                         json={"position_mm": [-300, 280, 420], "rotvec_rad": [3.14159265, 0, 0]})
            assert response.status_code == 202
        await page.wait_for_function(
            f"document.querySelector('#arm-ur10 .tcp').textContent !== {before!r}", timeout=10_000)
        await page.wait_for_function("document.querySelector('#arm-ur10 .state').textContent === 'reached'",
                                     timeout=20_000)
        # the top view drew the TCP marker where telemetry says it is
        drawn = await page.evaluate("""() => {
            const arm = window.armm.frame.arms.find(a => a.name === 'ur10');
            return arm.tcp.position_mm; }""")
        assert abs(drawn[0] + 300) < 1.5 and abs(drawn[1] - 280) < 1.5
        await page.screenshot(path=str(tmp_path / "dashboard.png"))
        assert not errors, errors


async def test_dashboard_form_sends_a_target_and_shows_refusals(config: ArmmConfig, browser) -> None:
    async with served(config) as (address, system):
        page = await live_page(browser, address, config)
        await page.select_option("#target-arm", "ur5")
        for axis, value in zip("xyz", ["2000", "0", "300"], strict=True):
            await page.fill(f"#target-{axis}", value)
        await page.click("#target-form button[type=submit]")
        await page.wait_for_function("document.getElementById('target-result').textContent.includes('422')")
        assert "workspace radius" in (await page.text_content("#target-result") or "")
        for axis, value in zip("xyz", ["300", "-250", "350"], strict=True):
            await page.fill(f"#target-{axis}", value)
        await page.click("#target-form button[type=submit]")
        # "(202)", not "202": the refusal above reads "… is 2022.4 mm from the workspace centre …"
        await page.wait_for_function("document.getElementById('target-result').textContent.includes('(202)')")
        assert system.arms["ur5"].target is not None
        await page.click("#estop")
        await page.wait_for_function("document.getElementById('estop-state').textContent.includes('ESTOP')")
        assert system.estop_latched


async def test_dashboard_draws_obstacles_and_the_closest_pair(config: ArmmConfig, tmp_path, browser) -> None:
    async with served(config) as (address, _system):
        async with client_for(address, config) as client:
            assert (await client.post("/api/v1/sim/bodies", json={"name": "OBS", "position_mm": [118, 337, 550]})
                    ).status_code == 201
            for _ in range(100):
                world = (await client.get("/api/v1/world")).json()
                if any(b["name"] == "OBS" for b in world["bodies"]):
                    break
            response = await client.post("/api/v1/objects", json={"label": "OBS", "body": "OBS",
                                                                    "dims_mm": [160, 60, 300], "kind": "static"})
            assert response.status_code == 201
            await client.post("/api/v1/arms/ur10/target", json={"position_mm": [38, 450, 467],
                                                                 "rotvec_rad": [3.14159265, 0, 0]})
        page = await live_page(browser, address, config)
        await page.wait_for_function("document.getElementById('objects').textContent.includes('OBS (static')")
        await page.wait_for_function(
            "document.querySelector('#arm-ur10 .clearance').textContent.includes('OBS')", timeout=15_000)
        # the OBB is drawn: the canvas has the box's fill colour somewhere
        drawn = await page.evaluate("""() => {
            const c = document.getElementById('topview');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) if (d[i] > 200 && d[i + 1] > 150 && d[i + 2] < 120) n++;
            return n; }""")
        assert drawn > 20
        await page.screenshot(path=str(tmp_path / "obstacles.png"))


async def test_dashboard_deflects_the_catheter_and_shows_the_coil_and_the_tip(config: ArmmConfig, browser) -> None:
    async with served(config) as (address, system):
        page = await live_page(browser, address, config)
        await page.fill("#deflect-angle", "150")
        await page.click("#deflect")
        await page.wait_for_function("document.getElementById('catheter-result').textContent.includes('422')")
        assert "largest tip angle" in (await page.text_content("#catheter-result") or "")
        await page.fill("#deflect-angle", "30")
        await page.click("#deflect")
        await page.wait_for_function("document.getElementById('catheter-result').textContent.includes('202')")
        await page.wait_for_function("document.getElementById('catheter').textContent.includes('holding')",
                                     timeout=60_000)
        text = await page.text_content("#catheter") or ""
        shown = re.search(r"predicted tip angle (-?[0-9.]+) °", text)
        assert shown is not None and abs(float(shown.group(1)) - 30.0) < 0.5, text
        assert "mT" in text
        # the coil axis is drawn in its colour on the top view
        drawn = await page.evaluate("""() => {
            const c = document.getElementById('topview');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            for (let i = 0; i < d.length; i += 4) {
                if (d[i] === 0xe1 && d[i + 1] === 0xa9 && d[i + 2] === 0x5f) return true;
            }
            return false; }""")
        assert drawn
        await page.fill("#insert-length", "10")
        await page.fill("#insert-speed", "10")
        await page.evaluate("document.getElementById('catheter-result').textContent = ''")
        await page.click("#insert")
        await page.wait_for_function("document.getElementById('catheter-result').textContent.includes('202')")
        assert system.cid.status().target_length_m > 0.009


async def test_dashboard_logs_in_with_its_token_holds_control_by_presence_and_an_absent_tab_lets_go(
        browser) -> None:
    """The console's token from its URL (then out of the address bar), who is in control shown, and
    presence renewed while the tab holds control; once the tab is closed, the lease lapses and the
    moving arm goes to standby ('operator absent')."""
    from armm_server.access.roles import Role
    from tests.conftest import config_with, until

    config = config_with(operator={"presence_timeout_s": 1.5})
    async with served(config) as (address, system):
        async with client_for(address, config) as client:
            await client.delete("/api/v1/control")  # the suites' token lets go: the tab takes control
        token = token_for(config, Role.operator, "console")
        page = await browser.new_page()
        await page.goto(f"http://{address}/?token={token}")
        await page.wait_for_function("document.getElementById('conn').textContent === 'live'", timeout=10_000)
        assert "token=" not in page.url
        await page.wait_for_function("document.getElementById('me').textContent === 'console (operator)'")
        await page.wait_for_function("document.getElementById('control-state').textContent === 'nobody in control'")
        await page.click("#control")
        await page.wait_for_function(
            "document.getElementById('control-state').textContent === 'in control: console (you)'")
        for axis, value in zip("xyz", ["300", "-250", "350"], strict=True):
            await page.fill(f"#target-{axis}", value)
        await page.select_option("#target-arm", "ur5")
        await page.click("#target-form button[type=submit]")
        await page.wait_for_function("document.getElementById('target-result').textContent.includes('(202)')")
        await page.wait_for_timeout(3000)  # twice the presence timeout: the tab renews it
        async with client_for(address, config, Role.viewer) as viewer:
            assert (await viewer.get("/api/v1/control")).json()["holder"] == "console"
            await page.close()  # the tab is gone: nobody renews
            await until(lambda: str(system.arms["ur5"].state) == "standby", 5.0)
            assert system.arms["ur5"].reason == "operator absent"
            assert (await viewer.get("/api/v1/control")).json()["holder"] is None
