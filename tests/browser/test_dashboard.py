"""The console in a real headless Chromium (Debian's package, driven by Playwright), its 3D view
drawn by WebGL on Chromium's software renderer (SwiftShader)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from armm_server.config import ArmmConfig
from tests.browser.chromium import ARGS, CHROMIUM, chromium_below_the_daemon
from tests.browser.conftest import console_config
from tests.conftest import client_for, served, served_daemon, token_for

pytestmark = pytest.mark.browser

@pytest.fixture
async def browser():
    """Chromium, launched before the daemon starts: the launch stalls this event loop a moment."""
    from playwright.async_api import async_playwright

    async with async_playwright() as p:
        instance = await p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        chromium_below_the_daemon()
        try:
            yield instance
        finally:
            await instance.close()


async def live_page(browser, address: str, config: ArmmConfig):
    """The console open in a new tab with the suites' token (which holds control), once its
    telemetry is live and its 3D view has drawn a frame."""
    page = await browser.new_page()
    await page.goto(f"http://{address}/?token={token_for(config)}")
    await page.wait_for_function("document.getElementById('conn').textContent === 'live'", timeout=10_000)
    await page.wait_for_function("window.armmView && window.armmView.describe().frames > 0", timeout=10_000)
    chromium_below_the_daemon()  # its GPU process's threads, now that it draws
    return page


SHOTS = Path(__file__).resolve().parents[2] / "build" / "screenshots"


async def shot(page, name: str) -> None:
    """A screenshot of the console as the test left it, into build/screenshots/ (README: the copies
    in docs/screenshots/ come from there)."""
    SHOTS.mkdir(parents=True, exist_ok=True)
    await page.screenshot(path=str(SHOTS / f"{name}.png"))


async def scene(page) -> dict:
    """What the 3D view holds now (window.armmView.describe())."""
    return await page.evaluate("window.armmView.describe()")


async def pixels(page) -> dict:
    """The 3D canvas as drawn: its checksum and the share of it that is not background."""
    return await page.evaluate("window.armmView.pixels()")


COUNT_COLOUR = """([r, g, b, tolerance]) => {
    const v = window.armmView; v.render();
    const gl = v.renderer.getContext(), w = gl.drawingBufferWidth, h = gl.drawingBufferHeight;
    const d = new Uint8Array(w * h * 4); gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, d);
    let n = 0;
    for (let i = 0; i < d.length; i += 4)
        if (Math.abs(d[i] - r) + Math.abs(d[i + 1] - g) + Math.abs(d[i + 2] - b) <= tolerance) n++;
    return n; }"""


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
        # its lamps (a mark and the words), its owner, its loop's figures
        lamps = await page.text_content("#arm-ur10 .lamps") or ""
        assert "● RTDE connected" in lamps and "● program running" in lamps and "● states arriving" in lamps, lamps
        assert await page.text_content("#arm-ur10 .owner") == "none"
        assert (await page.text_content("#arm-ur10 .loop") or "").startswith("period ")
        # the room in 3D: both arms as the planner's capsules and tools, drawn (not a blank canvas)
        await page.wait_for_function("window.armmView && window.armmView.describe().frames > 0", timeout=10_000)
        chromium_below_the_daemon()
        drawn = await scene(page)
        for name in ("ur10", "ur5"):
            assert drawn["arms"][name]["parts"].count("capsule") >= 6, drawn["arms"][name]
        assert "cylinder" in drawn["arms"]["ur10"]["parts"] and "box" in drawn["arms"]["ur5"]["parts"]
        assert drawn["cameras"] == 8  # the simulated rig's eight cameras, each its field of view
        assert drawn["arms"]["ur10"]["label"].startswith("ur10: idle") and not drawn["arms"]["ur10"]["target"]
        still = await pixels(page)
        assert still["drawn"] > 0.05, still
        before = await page.text_content("#arm-ur10 .tcp")
        async with client_for(address, config) as client:
            response = await client.post("/api/v1/arms/ur10/target",
                                         json={"position_mm": [-300, 280, 420], "rotvec_rad": [3.14159265, 0, 0]})
            assert response.status_code == 202
        await page.wait_for_function(
            f"document.querySelector('#arm-ur10 .tcp').textContent !== {before!r}", timeout=10_000)
        await page.wait_for_function("document.querySelector('#arm-ur10 .state').textContent === 'reached'",
                                     timeout=20_000)
        # the 3D view followed: the TCP where telemetry says, the target's ghost shown, other pixels
        drawn = await scene(page)
        tcp, ghost = drawn["arms"]["ur10"]["tcp_mm"], drawn["arms"]["ur10"]["target_mm"]
        assert abs(tcp[0] + 300) < 1.5 and abs(tcp[1] - 280) < 1.5 and abs(tcp[2] - 420) < 1.5, tcp
        assert ghost == [-300, 280, 420] and drawn["arms"]["ur10"]["label"].startswith("ur10: reached")
        moved = await pixels(page)
        assert moved["checksum"] != still["checksum"] and moved["drawn"] > 0.05
        for view in ("top", "ur10", "front"):  # the preset views move the camera
            await page.click(f".presets button[data-view={view}]")
            await page.wait_for_timeout(100)
            assert (await pixels(page))["checksum"] != moved["checksum"], view
        await page.click(".presets button[data-view=front]")
        await shot(page, "console")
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
        # the arm's own buttons: standby holds it (target kept), resume carries on to the target
        from tests.conftest import until

        await until(lambda: str(system.arms["ur5"].state) in ("moving", "reached"), 10.0)
        await page.click("#arm-ur5 button.standby")
        await until(lambda: str(system.arms["ur5"].state) == "standby", 5.0)
        assert system.arms["ur5"].target is not None
        await page.wait_for_function("document.querySelector('#arm-ur5 .state').textContent === 'standby'")
        assert await page.is_disabled("#arm-ur5 button.standby") and await page.is_disabled("#arm-ur5 button.restart")
        await page.click("#arm-ur5 button.resume")
        await page.wait_for_function(
            "document.querySelector('#arm-ur5 .command-result').textContent === 'resume: accepted (202)'")
        assert str(system.arms["ur5"].state) in ("moving", "reached")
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
        # the box and its safety sphere are drawn (its edges in their colour), with the closest pair
        await page.wait_for_function("window.armmView.describe().arms.ur10.pair", timeout=10_000)
        drawn = await scene(page)
        assert drawn["objects"]["OBS"] == {"shown": True, "label": "OBS"}
        assert drawn["bodies"]["OBS"] == "visible"
        assert await page.evaluate(COUNT_COLOUR, [0xfe, 0xca, 0x57, 60]) > 20
        await shot(page, "obstacles")


async def test_dashboard_deflects_the_catheter_and_shows_the_coil_and_the_tip(config: ArmmConfig, browser) -> None:
    async with served_daemon(config) as (address, daemon):
        system = daemon.system
        page = await live_page(browser, address, config)
        await page.fill("#deflect-angle", "150")
        await page.click("#deflect")
        await page.wait_for_function("document.getElementById('catheter-result').textContent.includes('422')")
        assert "largest tip angle" in (await page.text_content("#catheter-result") or "")
        await page.fill("#deflect-angle", "30")
        await page.click("#deflect")  # a preview first: the plan in numbers and in 3D, nothing moves
        await page.wait_for_selector("#deflect-preview:not([hidden])")
        previewed = (await scene(page))["preview"]
        assert previewed is not None and daemon.catheter.plan is None
        assert previewed["bend_points"] >= 10  # the planned bend, drawn before anything moves
        assert "plan: " in (await page.text_content("#deflect-preview") or "")
        await shot(page, "deflection-preview")
        await page.click("#deflect-confirm")
        await page.wait_for_function("document.getElementById('catheter-result').textContent.includes('202')")
        assert (await scene(page))["preview"] is None
        carried = daemon.catheter.plan.as_dict()  # what was carried out is what was shown
        assert carried["current_a"] == previewed["current_a"]
        assert max(abs(a - b) for a, b in zip(carried["coil"]["position_mm"], previewed["coil_mm"], strict=True)) < 0.01
        await page.wait_for_function("document.getElementById('catheter').textContent.includes('holding')",
                                     timeout=60_000)
        text = await page.text_content("#catheter") or ""
        shown = re.search(r"predicted tip angle (-?[0-9.]+) °", text)
        assert shown is not None and abs(float(shown.group(1)) - 30.0) < 0.5, text
        assert "mT" in text
        # the coil's axis to the tip, the tip's direction and the field there, in 3D
        await page.wait_for_function("window.armmView.describe().catheter", timeout=10_000)
        # the bend as the measured current makes it: from the segment's base to past the tip
        bend = (await scene(page))["bend_mm"]
        live = daemon.catheter.status()["predicted_shape_mm"]
        assert bend is not None and len(bend) == len(live)
        assert max(abs(a - b) for a, b in zip(bend[0], carried["base_mm"], strict=True)) < 0.01
        assert max(abs(a - b) for a, b in zip(bend[-1], live[-1], strict=True)) < 1.0
        await page.click(".presets button[data-view=ur10]")
        shown = await page.evaluate("""() => {  // on screen: the view without them differs
            const v = window.armmView, group = v.catheter.group;
            const with_ = v.pixels().checksum; group.visible = false;
            const without = v.pixels().checksum; group.visible = true;
            return with_ !== without; }""")
        assert shown
        await page.fill("#insert-length", "10")
        await page.fill("#insert-speed", "10")
        await page.evaluate("document.getElementById('catheter-result').textContent = ''")
        await page.click("#insert")
        await page.wait_for_function("document.getElementById('catheter-result').textContent.includes('202')")
        assert system.cid.status().target_length_m > 0.009


async def test_escape_stops_everything_and_the_reset_asks_first(config: ArmmConfig, browser) -> None:
    async with served(config) as (address, system):
        page = await live_page(browser, address, config)
        await page.focus("#target-x")  # typing in a field: the space bar is the field's ...
        await page.keyboard.press("Space")
        await page.wait_for_timeout(300)
        assert not system.estop_latched
        await page.keyboard.press("Escape")  # ... but Escape stops from anywhere
        await page.wait_for_function("document.getElementById('estop-state').textContent.includes('ESTOP')")
        assert system.estop_latched and all(str(a.state) == "estop" for a in system.arms.values())
        drawn = await scene(page)
        assert drawn["arms"]["ur10"]["label"].startswith("ur10: estop")  # in words, not by colour alone
        await page.click("#estop-reset")  # asks first
        assert await page.is_visible("#estop-confirm") and system.estop_latched
        await page.click("#estop-reset-cancel")
        assert not await page.is_visible("#estop-confirm") and system.estop_latched
        await page.click("#estop-reset")
        await page.click("#estop-reset-confirm")
        await page.wait_for_function("document.getElementById('estop-state').textContent === ''")
        assert not system.estop_latched
        await page.click("body")
        await page.keyboard.press("Space")  # no text field has the focus: the space bar stops too
        await page.wait_for_function("document.getElementById('estop-state').textContent.includes('ESTOP')")
        assert system.estop_latched


async def test_dashboard_logs_in_with_its_token_holds_control_by_presence_and_an_absent_tab_lets_go(
        browser) -> None:
    """The console's token from its URL (then out of the address bar), who is in control shown, and
    presence renewed while the tab holds control; once the tab is closed, the lease lapses and the
    moving arm goes to standby ('operator absent')."""
    from armm_server.access.roles import Role
    from tests.conftest import until

    config = console_config(operator={"presence_timeout_s": 1.5})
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


async def test_a_hand_driven_into_an_arm_raises_an_alarm_heard_and_acknowledged(config: ArmmConfig, browser) -> None:
    """The hand's body near the UR5 while it moves: emergency standby, an alarm banner naming the
    cause with a sound, the hand and its trigger distance in 3D, the body in the tracker panel; the
    acknowledgement reaches the daemon as an event (and so the audit log) with who sent it."""
    from tests.conftest import TEST_ACTOR, until

    async with served(config) as (address, system):
        page = await live_page(browser, address, config)
        async with client_for(address, config) as client:
            moved = await client.post("/api/v1/arms/ur5/target",
                                      json={"position_mm": [320.0, -260.0, 330.0], "rotvec_rad": [3.14159265, 0, 0]})
            assert moved.status_code == 202
            await until(lambda: str(system.arms["ur5"].state) in ("moving", "reached"), 10.0)
            tcp = (await client.get("/api/v1/arms/ur5")).json()["tcp"]["position_mm"]
            made = await client.post("/api/v1/sim/bodies",
                                     json={"name": "GLOVE", "position_mm": [tcp[0], tcp[1], tcp[2] + 150.0]})
            assert made.status_code == 201

            async def seen() -> bool:
                world = (await client.get("/api/v1/world")).json()
                return any(b["name"] == "GLOVE" and b["valid"] for b in world["bodies"])

            await until(seen, 10.0)
            hand = await client.post("/api/v1/objects", json={"label": "HAND", "body": "GLOVE", "kind": "dynamic",
                                                               "dims_mm": [80, 80, 80]})
            assert hand.status_code == 201, hand.text
        await until(lambda: str(system.arms["ur5"].state) == "emergency_standby", 10.0)
        await page.wait_for_selector("#alarm:not([hidden])", timeout=10_000)
        banner = await page.text_content("#alarm") or ""
        assert "WARNING" in banner or "ALARM" in banner  # in words, not by colour alone
        # the banner names the worst of the open alarms; the arm's is among them
        raised = await page.evaluate("window.armm.alarms.map(a => a.message)")
        assert any("emergency_standby" in m and "hand" in m for m in raised), raised
        assert await page.evaluate("window.armm.sounds") >= 1
        await shot(page, "alarm")
        drawn = await scene(page)
        assert drawn["objects"]["HAND"]["label"].startswith("HAND (hand, trigger ")
        assert "emergency_standby" in drawn["arms"]["ur5"]["label"]
        rows = await page.eval_on_selector_all("#tracker tbody tr", "rows => rows.map(r => r.textContent)")
        assert any(r.startswith("GLOVEvisible") for r in rows), rows
        seen_before = system.events.last_seq
        through = await page.evaluate("Math.max(...window.armm.alarms.map(a => a.seq))")
        await page.click("#alarm-ack")
        # the alarms acknowledged are gone (the banner hides, unless a newer one came meanwhile:
        # on a loaded host the room can stall and raise one, and that one stays)
        await page.wait_for_function(f"window.armm.alarms.every(a => a.seq > {through})", timeout=5_000)
        if not await page.evaluate("window.armm.alarms.length"):
            assert await page.is_hidden("#alarm")
        acks = [e for e in system.events.since(seen_before)[0] if e.kind == "alarm ack"]
        assert acks and acks[0].data["actor"] == TEST_ACTOR
        # the event list, filtered to warnings and above, says each one's level in words
        await page.select_option("#events-level", "warning")
        items = await page.eval_on_selector_all("#events li", "items => items.map(i => i.textContent)")
        assert items and all(" WARNING " in i or " ERROR " in i or " CRITICAL " in i for i in items), items


async def test_a_body_in_use_that_stops_updating_is_marked_and_heard_until_it_is_not_used(
        config: ArmmConfig, browser) -> None:
    """The tracker panel's watchdog: a body a dynamic obstacle follows goes out of sight; its row
    says it is not updating and what uses it, a sound repeats, and the daemon's alarm names the
    use; once the obstacle is removed the body is no longer in use and the sound stops."""
    from tests.conftest import until

    async with served(config) as (address, _system):
        page = await live_page(browser, address, config)
        async with client_for(address, config) as client:
            made = await client.post("/api/v1/sim/bodies", json={"name": "DRAPE", "position_mm": [0.0, 500.0, 300.0]})
            assert made.status_code == 201

            async def seen() -> bool:
                world = (await client.get("/api/v1/world")).json()
                return any(b["name"] == "DRAPE" and b["valid"] for b in world["bodies"])

            await until(seen, 10.0)
            followed = await client.post("/api/v1/objects", json={"label": "TRAY", "body": "DRAPE",
                                                                   "kind": "dynamic", "dims_mm": [200, 100, 50]})
            assert followed.status_code == 201, followed.text
            row = "[...document.querySelectorAll('#tracker tbody tr')].find(r => r.cells[0].textContent === 'DRAPE')"
            await page.wait_for_function(f"{row} && {row}.cells[4].textContent === 'in use: obstacle TRAY'",
                                         timeout=10_000)
            assert (await client.delete("/api/v1/sim/bodies/DRAPE")).status_code == 200
            await page.wait_for_function(f"{row}.cells[4].textContent.startsWith('NOT UPDATING')", timeout=10_000)
            assert "obstacle TRAY" in await page.evaluate(f"{row}.cells[4].textContent")
            await page.wait_for_function("window.armm.watchdog.sounds >= 2", timeout=10_000)  # it repeats
            raised = await page.evaluate("window.armm.alarms.map(a => a.message)")
            assert "body DRAPE lost while in use (obstacle TRAY)" in raised, raised
            await shot(page, "tracker-watchdog")
            assert (await client.delete("/api/v1/objects/TRAY")).status_code in (200, 204)
            await page.wait_for_function("window.armm.watchdog.stale.length === 0", timeout=10_000)
            quiet = await page.evaluate("window.armm.watchdog.sounds")
            await page.wait_for_timeout(2500)
            assert await page.evaluate("window.armm.watchdog.sounds") == quiet


async def test_the_last_60_s_are_plotted_from_the_telemetry(config: ArmmConfig, browser) -> None:
    async with served(config) as (address, _system):
        page = await live_page(browser, address, config)
        await page.wait_for_function("window.armmPlots && window.armmPlots.describe().samples > 60", timeout=15_000)
        plots = (await page.evaluate("window.armmPlots.describe()"))["plots"]
        assert set(plots) == {"clearance", "tcp-error", "loop-period", "coil-current", "insertion"}
        assert set(plots["clearance"]) == {"ur10", "ur5"} and plots["clearance"]["ur10"]["points"] > 60
        assert plots["loop-period"]["ur10"]["last"] > 0 and plots["coil-current"]["current"]["last"] == 0
        assert await page.evaluate("document.querySelectorAll('#plots canvas').length") == 5


async def test_a_target_dragged_in_3d_is_sent_only_on_move_and_reached(config: ArmmConfig, browser) -> None:
    from tests.conftest import until

    async with served(config) as (address, system):
        page = await live_page(browser, address, config)
        await page.select_option("#target-arm", "ur5")
        await page.click("#target-drag")
        start = (await scene(page))["gizmo"]
        tcp = system.arms["ur5"].as_dict()["tcp"]["position_mm"]
        assert start is not None and max(abs(a - b) for a, b in zip(start, tcp, strict=True)) < 2.0
        await page.evaluate("window.armmView.moveGizmo([300, -250, 350])")  # a nudge, as the keyboard would
        assert [await page.input_value(f"#target-{k}") for k in "xyz"] == ["300", "-250", "350"]
        assert "not sent" in (await page.text_content("#target-result") or "")
        # then a real drag with the mouse: the gizmo's x handle, pulled sideways on screen
        await page.click(".presets button[data-view=front]")
        handle = await page.evaluate("window.armmView.gizmoHandle('X')")
        assert handle is not None
        await page.mouse.move(handle["x"], handle["y"])
        await page.mouse.down()
        await page.mouse.move(handle["x"] - 40, handle["y"], steps=8)
        await page.mouse.up()
        dragged = [float(await page.input_value(f"#target-{k}")) for k in "xyz"]
        assert dragged[1:] == [-250, 350] and 15 < abs(dragged[0] - 300) < 200, dragged  # along x only
        assert max(abs(a - b) for a, b in zip((await scene(page))["gizmo"], dragged, strict=True)) <= 0.5
        await page.wait_for_timeout(500)
        assert system.arms["ur5"].target is None  # dragging sends nothing
        await page.click("#target-form button[type=submit]")
        await page.wait_for_function("document.getElementById('target-result').textContent.includes('(202)')")
        assert (await scene(page))["gizmo"] is None
        await until(lambda: str(system.arms["ur5"].state) == "reached", 30.0)
        reached = system.arms["ur5"].as_dict()["tcp"]["position_mm"]
        assert max(abs(a - b) for a, b in zip(reached, dragged, strict=True)) < 1.5


async def test_the_registration_run_shows_its_points_in_3d_and_its_figures(browser, tmp_path) -> None:
    """The automatic run started from the console: its points appear in 3D as the UR10 samples
    them, and its end is shown — the fit's FRE, leave-one-out TRE and rotation error, or why it
    failed (on this 2-core host a browser drawing in software can stall the room past the robot's
    watchdog mid-run: that is shown too). A fit from pairs then shows its figures either way."""
    from tests.integration.test_registration import TRUTH, pairs

    points = [[-450, -200, 300], [-250, -200, 450], [-350, 250, 300], [-250, 150, 350]]
    config = console_config(tracking={"registration": {"store": str(tmp_path / "registration.json"),
                                                       "reference_points_mm": points, "speed_mm_s": 250.0,
                                                       "samples": 6, "settle_s": 0.5}})
    config = config.model_copy(update={"simulation": config.simulation.model_copy(
        update={"tracker_to_global": TRUTH.tolist()})})
    async with served(config) as (address, _system):
        page = await live_page(browser, address, config)
        await page.wait_for_function("document.getElementById('registration').textContent.includes('in force')")
        await page.click("#registration-start")
        await page.wait_for_function("document.getElementById('registration-result').textContent.includes('(202)')")
        await page.wait_for_function("document.getElementById('registration').textContent.includes('point ')",
                                     timeout=30_000)
        await page.wait_for_function(
            "['automatic run: done', 'automatic run: failed'].some(w => "
            "document.getElementById('registration').textContent.includes(w))", timeout=90_000)
        text = await page.text_content("#registration") or ""
        drawn = (await scene(page))["registration_points"]
        if "automatic run: done" in text:
            assert "in force: auto" in text and "4 sampled" in text and drawn == 4, text
            assert float(re.search(r"FRE rms ([0-9.]+) mm", text).group(1)) < 1.0
            await shot(page, "registration")
        else:  # why it failed, and the points sampled before it did
            assert re.search(r"automatic run: failed, (\d) sampled — .+", text), text
            assert drawn == int(re.search(r"failed, (\d) sampled", text).group(1))
        async with client_for(address, config) as client:
            fitted = await client.post("/api/v1/registration/workspace", json={"pairs": pairs()})
            assert fitted.status_code == 200, fitted.text
        await page.wait_for_function("document.getElementById('registration').textContent.includes('in force: pairs')",
                                     timeout=10_000)
        text = await page.text_content("#registration") or ""
        assert "FRE rms" in text and "leave-one-out TRE rms" in text and "rotation error" in text, text
